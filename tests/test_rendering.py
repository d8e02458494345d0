"""fgbench's rendering settings (fgbench/rendering.py): culling changes no pixel, no multisampling,
and the low-dim physics stays as it was."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from fgbench.envs import EnvConfig, TaskEnv
from fgbench.rendering import FrustumCuller
from fgbench.taskspec import TASKS


def _frames_both_ways(env: TaskEnv, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """`camera`'s frame of the current state with culling and with robosuite's own render."""
    sim = env.env.sim
    ctx = sim._render_context_offscreen
    uncull = type(ctx).__mro__[1].render
    cam_id = sim.model.camera_name2id(camera)
    size = env.image_size
    ctx.render(size, size, camera_id=cam_id)
    culled = ctx.read_pixels(size, size).copy()
    uncull(ctx, size, size, camera_id=cam_id)
    return culled, ctx.read_pixels(size, size).copy()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_frustum_culling_changes_no_pixel(task):
    """Every camera of the image modality (transport: both wrists too), along random-action
    episodes from two seeds: the culled frame equals robosuite's, and culling did skip geoms."""
    env = TaskEnv(EnvConfig(task, modality="image"))
    try:
        skipped = []
        rng = np.random.default_rng(0)
        for seed in (0, 1):
            env.reset(seed)
            for step in range(8):
                env.step(rng.uniform(-1, 1, env.action_dim))
                for camera in env.cameras:
                    culled, reference = _frames_both_ways(env, camera)
                    assert np.array_equal(culled, reference), f"{task} {camera} seed {seed} step {step}"
                    skipped.append(int(env.env.sim._render_context_offscreen.fgbench_culler.outside.sum()))
        assert min(skipped) > 0, "culling skipped nothing, so this test checked nothing"
    finally:
        env.close()


def test_rendering_uses_no_multisampling_and_culls_after_a_hard_reset():
    env = TaskEnv(EnvConfig("lift", modality="image"))  # lift's resets are hard: a new context each
    try:
        for seed in (0, 1):
            env.reset(seed)
            ctx = env.env.sim._render_context_offscreen
            assert ctx.con.offSamples == 0 and env.env.sim.model.vis.quality.offsamples == 0
            assert ctx.fgbench_culler is not None
    finally:
        env.close()


def test_robosuite_s_renderer_keeps_its_samples_without_fast_render():
    env = TaskEnv(EnvConfig("lift", modality="image", fast_render=False))
    try:
        env.reset(0)
        assert env.env.sim._render_context_offscreen.con.offSamples == 4
        assert getattr(env.env.sim._render_context_offscreen, "fgbench_culler", None) is None
    finally:
        env.close()


def test_render_settings_leave_the_trajectory_unchanged():
    """The image env's physics is the low-dim env's: the same states along the same actions."""
    image, low_dim = TaskEnv(EnvConfig("can", modality="image")), TaskEnv(EnvConfig("can"))
    try:
        actions = np.random.default_rng(3).uniform(-1, 1, (15, image.action_dim))
        image.reset(4), low_dim.reset(4)
        for a in actions:
            image.step(a), low_dim.step(a)
        assert np.array_equal(image.env.sim.data.qpos, low_dim.env.sim.data.qpos)
    finally:
        image.close(), low_dim.close()


def test_frustum_culler_flags_a_geom_behind_the_camera_and_keeps_one_in_front():
    xml = """<mujoco><asset><mesh name="m" vertex="0 0 0  .1 0 0  0 .1 0  0 0 .1"/></asset>
      <worldbody><camera name="c" pos="0 0 0" xyaxes="1 0 0 0 1 0"/>
        <body name="a" pos="0 0 -1"><geom type="mesh" mesh="m"/></body>
        <body name="b" pos="0 0 1"><geom type="mesh" mesh="m"/></body>
        <body name="c" pos="3 0 -1"><geom type="mesh" mesh="m"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)  # the camera looks along -z
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scn, cam = mujoco.MjvScene(model, maxgeom=10), mujoco.MjvCamera()
    cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, 0
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), mujoco.MjvPerturb(), cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
    outside = FrustumCuller(model).outside_view(scn, data, 64, 64)
    assert outside.tolist() == [False, True, True]  # in front; behind; far off to the side (fovy 45)
