"""Every variant builds, steps and really differs from in-domain in what it claims."""

import fnmatch
import gc

import mujoco
import numpy as np
import pytest

from fgbench.envs import make_env
from fgbench.errors import FgbenchError, SpecError
from fgbench.taskspec import TASKS, get_task

ALL_VARIANTS = [(t, v) for t in TASKS.names() for v in get_task(t).variants]


@pytest.mark.parametrize("task, variant", ALL_VARIANTS)
def test_every_variant_builds_and_steps_low_dim(task, variant):
    with make_env(task, variant, "low_dim") as env:
        obs = env.reset(seed=3)
        assert set(obs) == set(env.modality.obs_keys)
        assert all(np.all(np.isfinite(v)) for v in obs.values())
        obs2, reward, success = env.step(np.zeros(env.action_dim))
        assert reward in (0.0, 1.0) and isinstance(success, bool)
        assert env.action_dim == (14 if task == "transport" else 7)


@pytest.mark.parametrize("task, variant", ALL_VARIANTS)
def test_every_variant_builds_and_steps_image(task, variant):
    with make_env(task, variant, "image") as env:
        obs = env.reset(seed=3)
        cams = env.spec.modality("image").cameras
        for cam in cams:
            img = obs[f"{cam}_image"]
            assert img.shape == (84, 84, 3) and img.dtype == np.uint8
            assert img.std() > 0, f"blank image from {cam}"
        obs2, _, _ = env.step(np.zeros(env.action_dim))
        assert not np.array_equal(obs2["robot0_eef_pos"], np.zeros(3))


def test_fast_render_really_turns_shadows_and_reflections_off():
    flags = mujoco.mjtRndFlag
    with make_env("lift", "in_domain", "image") as env:
        env.reset(0)
        scn = env.env.sim._render_context_offscreen.scn
        assert scn.flags[flags.mjRND_SHADOW] == 0 and scn.flags[flags.mjRND_REFLECTION] == 0
        env.reset(1)  # a hard reset builds a new render context: the flags must follow it
        scn = env.env.sim._render_context_offscreen.scn
        assert scn.flags[flags.mjRND_SHADOW] == 0 and scn.flags[flags.mjRND_REFLECTION] == 0


def _frames(env, seed: int, steps: int = 4, collect_garbage: bool = False, beside=None) -> np.ndarray:
    """agentview frames of a zero-action episode; `beside`: another env reset and stepped in between."""
    obs = env.reset(seed)
    if collect_garbage:
        gc.collect()
    if beside is not None:
        beside.reset(seed + 1)  # its new render context becomes the current one
    frames = [obs["agentview_image"]]
    for _ in range(steps):
        obs, _, _ = env.step(np.zeros(env.action_dim))
        frames.append(obs["agentview_image"])
        if beside is not None:
            beside.step(np.zeros(beside.action_dim))
    return np.stack(frames)


def test_frames_survive_the_garbage_collector_and_a_second_rendering_env():
    """A hard reset leaves the previous sim's render context to be freed; freed by the garbage
    collector while the new context was current, it deleted the new one's framebuffers and every
    later frame of the episode was uninitialised memory (2 of 50 lift image demos were). A second
    env's context, current after its reset, must not take the first env's frames either."""
    with make_env("lift", "in_domain", "image") as env:
        reference = _frames(env, 3)
        assert np.abs(np.diff(reference.astype(int), axis=2)).mean() < 10  # a scene, not noise
        for _ in range(3):
            np.testing.assert_array_equal(_frames(env, 3, collect_garbage=True), reference)
        with make_env("lift", "ood_material", "image") as other:
            np.testing.assert_array_equal(_frames(env, 3, beside=other), reference)
        np.testing.assert_array_equal(_frames(env, 3, collect_garbage=True), reference)  # after it was closed


def test_images_are_right_way_up():
    """MuJoCo renders bottom-up; the observation must be that render flipped (top row first)."""
    with make_env("lift", "in_domain", "image") as env:
        obs = env.reset(0)
        raw = env.env.sim.render(camera_name="agentview", width=84, height=84)
    assert not np.array_equal(raw, obs["agentview_image"])
    np.testing.assert_array_equal(raw[::-1], obs["agentview_image"])


def test_same_seed_same_initial_state_and_different_seeds_differ():
    with make_env("lift", "in_domain") as env:
        env.reset(11)
        a = env.get_state()
        env.reset(12)
        b = env.get_state()
        env.reset(11)
        c = env.get_state()
    np.testing.assert_array_equal(a, c)
    assert not np.array_equal(a, b)
    with make_env("lift", "in_domain") as other:  # a second process-local env gives the same
        other.reset(11)
        np.testing.assert_array_equal(a, other.get_state())


def test_seeded_episode_replays_identically():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(15, 7))
    runs = []
    for _ in range(2):
        with make_env("square", "ood_position") as env:
            env.reset(5)
            runs.append(np.stack([env.step(a)[0]["object"] for a in actions]))
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("task, variant, sim", [("can", "in_domain", "reference"), ("square", "ood_position", "fast"),
                                                ("tool_hang", "in_domain", "fast")])
def test_soft_resets_give_the_hard_reset_s_state_and_episode_bit_for_bit(task, variant, sim):
    """A soft reset from the middle of another episode: the seeded initial state a hard reset gives,
    and the same 20 steps after it, to the last bit, on either control-step path."""
    from fgbench.envs import EnvConfig, TaskEnv

    actions = np.random.default_rng(1).uniform(-0.5, 0.5, size=(20, 7))
    with TaskEnv(EnvConfig(task, variant, sim=sim)) as soft, TaskEnv(EnvConfig(task, variant, sim=sim)) as hard:
        hard.soft_resets = False
        assert soft.reset_reason is None and "turned off" in hard.reset_reason
        soft.reset(3)
        for a in actions[:7]:
            soft.step(a)
        for seed in (4, 5):
            states = []
            for env in (soft, hard):
                env.reset(seed)
                first = env.get_state()
                for a in actions:
                    env.step(a)
                states.append((first, env.get_state(), env.env.timestep, env.is_success()))
            np.testing.assert_array_equal(states[0][0], states[1][0])
            np.testing.assert_array_equal(states[0][1], states[1][1])
            assert states[0][2:] == states[1][2:]


def test_a_task_whose_model_is_drawn_per_seed_resets_hard_with_the_reason():
    """Lift draws its cube's size from the env's rng when it builds the model: a soft reset would
    keep the last episode's cube, so every reset is hard, and says why."""
    with make_env("lift", "in_domain") as env:
        env.reset(0)
        assert "Lift's model draws random numbers" in env.reset_reason
        sim = env.env.sim
        env.reset(1)
        assert env.env.sim is not sim  # rebuilt


def test_soft_reset_frames_equal_hard_reset_frames():
    from fgbench.envs import EnvConfig, TaskEnv

    with TaskEnv(EnvConfig("can", modality="image")) as soft, TaskEnv(EnvConfig("can", modality="image")) as hard:
        hard.soft_resets = False
        soft.reset(8)
        frames = [env.reset(9)["agentview_image"] for env in (soft, hard)]
        assert soft.reset_reason is None
    np.testing.assert_array_equal(frames[0], frames[1])


def _matching_samplers(env, pattern):
    from fgbench.envs import _iter_samplers

    return [s for s in _iter_samplers(env.env.placement_initializer) if fnmatch.fnmatchcase(s.name, pattern)]


_DRAW = {"x_range": lambda s: s._sample_x(None), "y_range": lambda s: s._sample_y(None)}


@pytest.mark.parametrize("task, variant", [(t, v) for t, v in ALL_VARIANTS if get_task(t).variant(v).placements])
def test_placement_variants_sample_in_the_new_range(task, variant):
    """The env's own samplers carry the variant's ranges; many draws land in them, and outside
    the in-domain range wherever the new range is not inside the old one."""
    with make_env(task, "in_domain") as base, make_env(task, variant) as env:
        base.reset(0)
        env.reset(0)
        for change in get_task(task).variant(variant).placements:
            samplers = _matching_samplers(env, change.sampler)
            assert samplers
            for sampler in samplers:
                [old] = _matching_samplers(base, sampler.name)
                changed = []
                for attr in ("x_range", "y_range", "rotation"):
                    new = getattr(change, attr)
                    if new is None:
                        continue
                    assert tuple(getattr(sampler, attr)) == new
                    old_range = tuple(getattr(old, attr))
                    changed.append(not np.allclose(old_range, new, atol=1e-9))
                    if attr not in _DRAW:
                        continue  # rotations: checked on real spawns (tool_hang) below
                    draws = np.array([_DRAW[attr](sampler) for _ in range(300)])
                    assert draws.min() >= new[0] - 1e-9 and draws.max() <= new[1] + 1e-9
                    if new[0] < old_range[0] - 1e-9 or new[1] > old_range[1] + 1e-9:
                        assert np.any((draws < old_range[0] - 1e-6) | (draws > old_range[1] + 1e-6))
                assert any(changed), f"{variant} leaves {sampler.name} as in-domain"


def _spawns(task, variant, key, n=8):
    with make_env(task, variant) as env:
        return np.array([env.reset(seed).__class__ and env.raw_obs[key].copy() for seed in range(n)])


def test_lift_cube_really_spawns_in_the_shifted_range():
    base = _spawns("lift", "in_domain", "cube_pos")
    far = _spawns("lift", "ood_far_position", "cube_pos")
    assert np.all(np.abs(base[:, :2]) <= 0.03 + 1e-6)
    assert np.all((far[:, :2] >= 0.05 - 1e-6) & (far[:, :2] <= 0.10 + 1e-6))
    shifted = _spawns("lift", "ood_position", "cube_pos", n=16)
    assert np.all((shifted[:, 0] >= -0.05 - 1e-6) & (shifted[:, 0] <= 0.03 + 1e-6))
    assert np.all((shifted[:, 1] >= -0.01 - 1e-6) & (shifted[:, 1] <= 0.03 + 1e-6))


def test_square_nut_and_tool_hang_objects_really_spawn_shifted():
    nut = _spawns("square", "ood_position", "SquareNut_pos")
    assert np.all((nut[:, 0] >= -0.125 - 1e-6) & (nut[:, 0] <= -0.12 + 1e-6))
    stand = _spawns("tool_hang", "ood_stand_position", "base_pos", n=3)
    np.testing.assert_allclose(stand[:, :2], [[-0.10, 0.0]] * 3, atol=1e-6)
    base_tool = _spawns("tool_hang", "in_domain", "tool_pos", n=4)
    ood_tool = _spawns("tool_hang", "ood_tool_position", "tool_pos", n=4)
    assert np.all(base_tool[:, 1] <= -0.18 + 1e-6) and np.all(ood_tool[:, 1] >= -0.20 - 1e-6)


def test_tool_hang_wrench_rotation_really_changes():
    def yaws(variant):
        with make_env("tool_hang", variant) as env:
            out = []
            for seed in range(4):
                env.reset(seed)
                w, x, y, z = env.raw_obs["tool_quat"][[3, 0, 1, 2]]  # robosuite obs quats are xyzw
                out.append(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
            return np.degrees(out)

    assert np.all(np.abs(yaws("in_domain") - (-110)) <= 10.5)
    assert np.all(np.abs(yaws("ood_tool_rotation") - 60) <= 10.5)


def _material(env, name):
    model = env.env.sim.model._model
    return model, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)


def test_lift_material_and_texture_variants():
    with make_env("lift", "ood_material", "image") as env, make_env("lift", "in_domain", "image") as base:
        model, mid = _material(env, "cube_redwood_mat")
        assert (model.mat_specular[mid], model.mat_shininess[mid]) == pytest.approx((0.7, 0.2))
        bmodel, bmid = _material(base, "cube_redwood_mat")
        assert (bmodel.mat_specular[bmid], bmodel.mat_shininess[bmid]) == pytest.approx((0.4, 0.1))
    with make_env("lift", "ood_texture", "image") as env, make_env("lift", "in_domain", "image") as base:
        tex = [t.get("file") for t in env.env.model.asset.iter("texture") if t.get("name") == "cube_redwood"]
        assert tex[0].endswith("blue-wood.png")
        a, b = env.reset(4), base.reset(4)
        np.testing.assert_array_equal(a["robot0_eef_pos"], b["robot0_eef_pos"])
        assert not np.array_equal(a["agentview_image"], b["agentview_image"])  # the cube looks different
        # a blue cube: more blue than red where the two frames differ
        diff = np.any(a["agentview_image"] != b["agentview_image"], axis=-1)
        pix = a["agentview_image"][diff].astype(float)
        assert pix[:, 2].mean() > pix[:, 0].mean()


def test_lift_texture_changes_images_only():
    with make_env("lift", "ood_texture") as env, make_env("lift", "in_domain") as base:
        np.testing.assert_array_equal(env.reset(2)["object"], base.reset(2)["object"])


def test_can_becomes_a_milk_carton_and_square_nut_round():
    with make_env("can", "ood_object") as env:
        env.reset(0)
        assert env.env.obj_to_use == "Milk" and "Milk_pos" in env.raw_obs
    with make_env("can", "in_domain") as env:
        env.reset(0)
        assert env.env.obj_to_use == "Can"
    with make_env("square", "ood_nut_shape") as env:
        env.reset(0)
        assert env.env.obj_to_use == "RoundNut" and "RoundNut_pos" in env.raw_obs
    with make_env("square", "ood_all") as env:  # round nut and shifted x together
        nut = env.reset(0) and env.raw_obs["RoundNut_pos"]
        assert -0.125 - 1e-6 <= nut[0] <= -0.12 + 1e-6


def test_transport_trash_cube_is_blue():
    with make_env("transport", "ood_texture") as env:
        tex = {t.get("name"): t.get("file") for t in env.env.model.asset.iter("texture")}
        assert tex["trash_redwood"].endswith("blue-wood.png")


def test_unknown_names_and_bad_actions_give_clear_errors():
    from fgbench.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="known tasks"):
        make_env("stack")
    with pytest.raises(UnknownNameError, match="ood_position"):
        make_env("lift", "ood_nothing")
    with make_env("lift") as env:
        env.reset(0)
        with pytest.raises(FgbenchError, match=r"takes \(7,\)"):
            env.step(np.zeros(3))


def test_variant_naming_a_missing_sampler_or_material_fails_clearly(tmp_path, fresh_task_registry):
    from fgbench.taskspec import load_task_file

    path = tmp_path / "t.toml"
    path.write_text("""
name = "bad_lift"
env_name = "Lift"
robots = ["Panda"]
horizon = 50
[modalities.low_dim]
obs_keys = ["object"]
[variants.in_domain]
[variants.ood_sampler]
placements = [{ sampler = "NoSuchSampler", x_range = [0, 0.1] }]
[variants.ood_material]
materials = [{ material = "no_mat", specular = 0.5 }]
""")
    load_task_file(path)
    with pytest.raises(SpecError, match="NoSuchSampler.*ObjectSampler"):
        make_env("bad_lift", "ood_sampler")
    with pytest.raises(SpecError, match="material 'no_mat' not in this environment"):
        make_env("bad_lift", "ood_material")


@pytest.mark.parametrize("config", [("lift", "in_domain", "low_dim", False), ("can", "ood_object", "image", True),
                                    ("transport", "in_domain", "low_dim", True)])
def test_env_args_describe_the_built_environment_without_building_one(config):
    from fgbench.envs import EnvConfig, TaskEnv, env_args

    cfg = EnvConfig(*config[:3], record_frames=config[3])
    args = env_args(cfg)
    with TaskEnv(cfg) as env:
        assert args["env_name"] == env.env_name == type(env.env).__mro__[1].__name__
        assert args["env_kwargs"]["camera_names"] == list(env.cameras)
        if env.cameras:  # without cameras robosuite is given a placeholder it never renders
            assert list(env.cameras) == list(env.env.camera_names)
        assert args["env_kwargs"]["camera_heights"] == env.image_size
        assert {k: args["env_kwargs"][k] for k in env.env_kwargs} == env.env_kwargs
        assert args["env_kwargs"]["horizon"] == env.spec.horizon


def test_rendering_then_training_in_one_process_does_not_crash():
    """Mesa's LLVM (software rendering) and triton's LLVM used to segfault the process together."""
    import subprocess
    import sys

    code = ("import fgbench.envs as E, torch\n"
            "with E.make_env('lift', 'in_domain', 'image') as env: env.reset(0)\n"
            "m = torch.nn.Linear(3, 3); opt = torch.optim.Adam(m.parameters())\n"
            "m(torch.randn(2, 3)).sum().backward(); opt.step(); print('trained')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "trained" in done.stdout, done.stderr[-2000:]


def test_artifacts_that_hold_frames_are_keyed_by_the_render_revision(tmp_path, monkeypatch):
    """Frames made before a rendering fix are not reused after it; low-dim demos keep their keys."""
    from fgbench import rendering
    from fgbench.demos import DemoConfig, attempts_dir, demo_path
    from fgbench.rollout import CollectConfig, rollout_path

    policy = tmp_path / "policy.pt"
    policy.write_bytes(b"weights")
    keys = lambda: (demo_path(DemoConfig("lift", "image")), attempts_dir(DemoConfig("lift", "image")),  # noqa: E731
                    rollout_path(policy, CollectConfig("lift", "low_dim", record_frames=True)),
                    demo_path(DemoConfig("lift")), rollout_path(policy, CollectConfig("lift", record_frames=False)))
    before = keys()
    monkeypatch.setattr(rendering, "RENDER_REVISION", rendering.RENDER_REVISION + 1)
    after = keys()
    assert [a != b for a, b in zip(before, after)] == [True, True, True, False, False]
