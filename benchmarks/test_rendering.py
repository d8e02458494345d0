"""Image rendering: frames/s per camera at the settings fgbench renders with, against robosuite's defaults.

    fgbench       84 x 84, the env exactly as TaskEnv builds it (EnvConfig.fast_render=True); the
                  label says which scene flags are really in effect after a reset
    84-flags-off  84 x 84 with shadows and reflections switched off after the reset (what
                  fast_render means to do)
    84-shadows    84 x 84, fast_render=False: robosuite's default scene flags
    robosuite     robosuite's defaults: 256 x 256, shadows and reflections on (the baseline)

One frame = the offscreen renderer's sim.render(camera) of the current state, as robosuite's
camera observables call it once per camera per control step.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from benchutil import set_figure, size

CAMERAS = ["agentview", "robot0_eye_in_hand"]  # the image modality's cameras
SETTINGS = {"fgbench": (84, True), "84-flags-off": (84, True), "84-shadows": (84, False), "robosuite": (256, False)}
FRAMES = size(40, 10)


@pytest.fixture(scope="module")
def envs():
    from fgbench.envs import EnvConfig, TaskEnv

    out = {}
    for name, (px, fast) in SETTINGS.items():
        if px == 84:
            out[name] = TaskEnv(EnvConfig("lift", modality="image", fast_render=fast))
        else:  # robosuite's own constructor defaults (camera size, scene flags)
            from fgbench.envs import import_robosuite
            from robosuite.controllers import load_composite_controller_config

            rs = import_robosuite()
            env = rs.make("Lift", robots="Panda", controller_configs=load_composite_controller_config(controller="BASIC"),
                          has_renderer=False, has_offscreen_renderer=True, use_camera_obs=True, camera_names=CAMERAS,
                          control_freq=20)
            out[name] = env
    for env in out.values():
        (env.reset(0) if hasattr(env, "config") else env.reset())
    import mujoco

    flags = out["84-flags-off"].env.sim._render_context_offscreen.scn.flags
    flags[mujoco.mjtRndFlag.mjRND_SHADOW] = flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    yield out
    for env in out.values():
        env.close()


@pytest.mark.parametrize("camera", CAMERAS)
@pytest.mark.parametrize("setting", list(SETTINGS))
def test_render(benchmark, setting, camera, envs):
    env = envs[setting]
    sim = env.env.sim if hasattr(env, "config") else env.sim
    import mujoco

    px, _ = SETTINGS[setting]
    frame = sim.render(width=px, height=px, camera_name=camera)
    flags = sim._render_context_offscreen.scn.flags
    on = [n for n, f in (("shadows", mujoco.mjtRndFlag.mjRND_SHADOW), ("reflections", mujoco.mjtRndFlag.mjRND_REFLECTION))
          if flags[f]]
    assert frame.shape == (px, px, 3) and np.asarray(frame).std() > 0
    benchmark.pedantic(lambda: sim.render(width=px, height=px, camera_name=camera), rounds=FRAMES, iterations=1,
                       warmup_rounds=2)
    info = dict(id=f"render/{setting}/{camera}", group="rendering", kind="rate", unit="frames/s",
                figure=f"render {camera}, {px}x{px} [{setting}], " + (" and ".join(on) + " on" if on else "shadows and reflections off"),
                notes=[f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}"])
    if setting == "fgbench" and on:
        info["notes"].append("EnvConfig.fast_render asked for shadows and reflections off, but they are on after reset")
    if setting != "robosuite":
        info["baseline"] = f"render/robosuite/{camera}"
    set_figure(benchmark, **info)


# -- the image control step: fgbench's frames now against render revision 2's -------------------
IMAGE_TASKS = ["lift", "can", "square", "tool_hang", "transport"]
IMAGE_STEPS = size(30, 8)
IMAGE_ROUNDS = size(5, 2)


def _revision_2_env(task: str):
    """An image TaskEnv rendering as fgbench did at RENDER_REVISION 2: shadows and reflections
    off (set after every reset, as fast_render then did), MuJoCo's 4 samples per pixel, no culling."""
    from fgbench.envs import EnvConfig, TaskEnv

    env = TaskEnv(EnvConfig(task, modality="image", fast_render=False))
    reset = env.reset

    def reset_as_revision_2(seed):
        import mujoco

        reset(seed)
        flags = env.env.sim._render_context_offscreen.scn.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return env.refresh()

    env.reset = reset_as_revision_2
    return env


@pytest.mark.parametrize("task", IMAGE_TASKS)
def test_image_control_step(benchmark, task):
    """One image control step (the fast control step and every camera of the image modality),
    fgbench's rendering now against revision 2's, in interleaved rounds from one seeded state."""
    import time

    from fgbench.envs import EnvConfig, TaskEnv

    envs = {"now": TaskEnv(EnvConfig(task, modality="image")), "revision 2": _revision_2_env(task)}
    samples = {name: env.env.sim.model.vis.quality.offsamples for name, env in envs.items()}
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (IMAGE_STEPS, envs["now"].action_dim))
    seconds: dict[str, list[float]] = {name: [] for name in envs}

    def one_round() -> None:
        for name, env in envs.items():
            env.reset(0)
            start = time.perf_counter()
            for a in actions:
                env.step(a)
            seconds[name].append(time.perf_counter() - start)

    for env in envs.values():  # compiled, caches warm
        env.reset(0)
        env.step(actions[0])
    benchmark.pedantic(one_round, rounds=IMAGE_ROUNDS, iterations=1)
    ms = {name: float(np.median(s)) / IMAGE_STEPS * 1e3 for name, s in seconds.items()}
    cameras = ", ".join(envs["now"].cameras)
    figures = [dict(id=f"image_step/{task}/revision2", group="rendering", kind="time", unit="ms", value=ms["revision 2"],
                    figure=f"{task} image control step, render revision 2 ({samples['revision 2']} samples/pixel, "
                           f"no culling; {cameras})"),
               dict(id=f"image_step/{task}/now", group="rendering", kind="time", unit="ms", value=ms["now"],
                    baseline=f"image_step/{task}/revision2",
                    figure=f"{task} image control step, fgbench's rendering ({samples['now']} samples/pixel, "
                           f"frustum culling; {cameras})",
                    target={"on": "ratio", "op": "<=", "value": 0.5, "text": "<= 1/2 of revision 2's (>= 2x)"},
                    notes=[f"fast control step on both; medians of {IMAGE_ROUNDS} interleaved rounds of {IMAGE_STEPS} steps"])]
    for env in envs.values():
        env.close()
    set_figure(benchmark, id=f"image_step/{task}/round", group="rendering", kind="time", unit="ms", work=IMAGE_STEPS,
               figure=f"{task}: one interleaved round of both renderings (per image control step)", figures=figures)
