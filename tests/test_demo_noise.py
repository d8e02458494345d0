"""Noise-injected (DART) demos, per-task demo/policy defaults, and the cache keys they must not move."""

import textwrap
from dataclasses import asdict

import numpy as np
import pytest

from fgbench import cache, demos
from fgbench.demos import DemoConfig, demo_path, noise_mask, run_expert_episode
from fgbench.envs import EnvConfig, TaskEnv
from fgbench.errors import SpecError
from fgbench.pipeline import DEFAULT_DEMOS, default_demos, policy_config
from fgbench.taskspec import load_task_file

# Hashes of the default configs at the commit before `action_noise` and the task files' [demos] /
# [policy] tables existed (2b28306). The can demos, policies and rollouts already cached are keyed
# by them; the policy ones are also in results/policies.csv (policy_config_hash). Lift's demo key
# moved on purpose when its expert learnt to hold the cube (tasks/lift.toml, post_success_steps).
DEMO_CONFIG_HASHES = {"can": "df6618ec5aa8ec0c"}
POLICY_CONFIG_HASHES = {"lift": "23cc7c19b5f00129", "can": "8ecd603ecde3bf72"}


@pytest.mark.parametrize("task", ["can"])
def test_default_cache_keys_are_unchanged(task):
    # on robosuite's own control step, which made every demo before the fast one existed
    config = DemoConfig(task, sim="reference")
    assert cache.config_hash(config.hashed()) == DEMO_CONFIG_HASHES[task]
    assert cache.config_hash(DemoConfig(task, action_noise=0.0, sim="reference").hashed()) == DEMO_CONFIG_HASHES[task]
    assert cache.config_hash(DemoConfig(task, post_success_steps=demos.POST_SUCCESS_STEPS,
                                        sim="reference").hashed()) == DEMO_CONFIG_HASHES[task]
    assert demo_path(DemoConfig(task, sim="fast")) != demo_path(config)  # the fast path has demos of its own
    # the demo path hashes exactly what it hashed before: the old fields, then the expert's version
    added = ("action_noise", "post_success_steps", "gripper_delay", "sim")
    old_fields = {k: v for k, v in asdict(config.resolved()).items() if k not in added}
    assert old_fields["max_attempts_factor"] == 3  # resolved from the task file's default
    assert demo_path(config) == cache.artifact_path("demos", f"{task}-low_dim", old_fields,
                                                    demos._expert_version(task))
    assert cache.config_hash(policy_config(task, "low_dim").hashed()) == POLICY_CONFIG_HASHES[task]


def test_policy_config_keys_are_unchanged():
    assert cache.config_hash(policy_config("lift", "low_dim").hashed()) == POLICY_CONFIG_HASHES["lift"]


def test_post_success_steps_come_from_the_task_file_and_key_the_demos():
    from fgbench.taskspec import get_task

    assert DemoConfig("lift").resolved().post_success_steps == get_task("lift").demos["post_success_steps"] > 5
    assert DemoConfig("can").resolved().post_success_steps == demos.POST_SUCCESS_STEPS  # no entry: robomimic's 5
    assert demo_path(DemoConfig("lift", post_success_steps=5)) != demo_path(DemoConfig("lift"))


def test_lift_demo_records_the_expert_holding_the_cube_after_success():
    hold = 30
    _, episode, _ = run_expert_episode((EnvConfig("lift"), SEED, 0.0, hold))
    assert episode is not None
    first = episode.attrs["first_success_step"]
    assert len(episode.actions) == first + hold + 1  # stops exactly `hold` steps after success
    cube_z = episode.next_obs["object"][:, 2]
    eef = episode.next_obs["robot0_eef_pos"]
    # still: the last 10 steps move the hand by under 5 mm and the cube stays above the success height
    assert np.linalg.norm(eef[-1] - eef[-10]) < 0.005
    assert cube_z[-1] > cube_z[0] + 0.04


def test_noise_is_part_of_the_key_when_it_is_on():
    base = demo_path(DemoConfig("lift"))
    assert demo_path(DemoConfig("lift", action_noise=0.1)) != base
    assert demo_path(DemoConfig("lift", action_noise=0.1)) != demo_path(DemoConfig("lift", action_noise=0.2))


def test_none_takes_the_task_files_default(tmp_path, fresh_task_registry):
    path = tmp_path / "noisy_lift.toml"
    path.write_text(textwrap.dedent("""
        name = "noisy_lift"
        env_name = "Lift"
        robots = ["Panda"]
        horizon = 50
        [modalities.low_dim]
        obs_keys = ["robot0_eef_pos", "object"]
        [variants.in_domain]
        [demos]
        action_noise = 0.2
        n = 7
        [policy.low_dim]
        steps = 123
        encoder_sizes = [64, 64]
    """))
    load_task_file(path)
    assert DemoConfig("noisy_lift").resolved().action_noise == 0.2
    assert DemoConfig("noisy_lift", action_noise=0.0).resolved().action_noise == 0.0
    assert DemoConfig("noisy_lift").hashed()["action_noise"] == 0.2
    assert DemoConfig("noisy_lift").hashed() == DemoConfig("noisy_lift", action_noise=0.2).hashed()
    config = policy_config("noisy_lift", "low_dim")
    assert config.steps == 123 and config.encoder_sizes == (64, 64)
    assert policy_config("noisy_lift", "low_dim", steps=7).steps == 7  # a call still overrides the task
    assert DemoConfig("lift").resolved().action_noise == 0.0  # no [demos] table: no noise
    assert default_demos("noisy_lift") == 7 and default_demos("lift") == DEFAULT_DEMOS == 50


@pytest.mark.parametrize("extra, message", [
    ("[demos]\nnoise = 0.1", "unknown key"),
    ("[demos]\naction_noise = -0.1", ">= 0"),
    ("[demos]\nn = 0", "positive integer"),
    ("[demos]\npost_success_steps = 0", "positive integer"),
    ("[demos]\ngripper_delay = -1", "integer >= 0"),
    ("[demos]\ngripper_delay = 1.5", "integer >= 0"),
    ("[policy.image]\nsteps = 3", "not a modality of this task"),
])
def test_malformed_demo_and_policy_tables(tmp_path, extra, message, fresh_task_registry):
    path = tmp_path / "bad.toml"
    path.write_text(textwrap.dedent("""
        name = "bad"
        env_name = "Lift"
        robots = ["Panda"]
        horizon = 50
        [modalities.low_dim]
        obs_keys = ["robot0_eef_pos"]
        [variants.in_domain]
    """) + extra + "\n")
    with pytest.raises(SpecError, match=message):
        load_task_file(path)


def test_unknown_policy_keys_are_rejected_by_policy_config(tmp_path, fresh_task_registry):
    path = tmp_path / "bad_policy.toml"
    path.write_text(textwrap.dedent("""
        name = "bad_policy"
        env_name = "Lift"
        robots = ["Panda"]
        horizon = 50
        [modalities.low_dim]
        obs_keys = ["robot0_eef_pos"]
        [variants.in_domain]
        [policy.low_dim]
        layers = 3
    """))
    load_task_file(path)
    with pytest.raises(SpecError, match=r"\[policy.low_dim\] has unknown key\(s\) \['layers'\]"):
        policy_config("bad_policy", "low_dim")


def test_square_defaults_come_from_its_task_file():
    from fgbench.taskspec import get_task

    spec = get_task("square")
    assert default_demos("square") == spec.demos["n"]
    assert DemoConfig("square").resolved().action_noise == spec.demos["action_noise"] > 0
    assert policy_config("square", "low_dim").steps == spec.policy["low_dim"]["steps"]


def test_noise_mask_leaves_each_grippers_dim_alone():
    assert noise_mask(7).tolist() == [True] * 6 + [False]
    assert noise_mask(14).tolist() == ([True] * 6 + [False]) * 2


SEED = demos.DEMO_SEED_OFFSET


def test_noisy_demo_records_the_experts_clean_action(monkeypatch):
    """The arm executes expert + noise (seeded by the episode's seed), the demo records the expert."""
    clean, executed = [], []
    real_expert, real_step = demos.get_expert, TaskEnv.step

    def logging_expert(task):
        cls = real_expert(task)

        def make(env):
            expert = cls(env)

            def act(obs):
                a = expert(obs)
                clean.append(np.clip(a, -1.0, 1.0))
                return a
            return act
        return make

    def logging_step(self, action):
        executed.append(np.asarray(action).copy())
        return real_step(self, action)

    monkeypatch.setattr(demos, "get_expert", logging_expert)
    monkeypatch.setattr(TaskEnv, "step", logging_step)
    sigma = 0.1
    seed, episode, _ = run_expert_episode((EnvConfig("lift"), SEED, sigma))
    assert episode is not None, "the lift expert should succeed on this seed even with a little noise"
    n = len(episode.actions)
    np.testing.assert_array_equal(episode.actions, np.stack(clean[:n]))
    rng = np.random.default_rng([SEED, 2])
    expected = np.stack([np.clip(a + noise_mask(7) * rng.normal(0.0, sigma, 7), -1.0, 1.0) for a in clean[:n]])
    np.testing.assert_allclose(np.stack(executed[:n]), expected)
    assert not np.allclose(episode.actions[:, :6], expected[:, :6])  # the arm really got noise
    np.testing.assert_array_equal(expected[:, 6], episode.actions[:, 6])  # the gripper never does


def test_noisy_demos_are_deterministic_and_differ_from_clean_ones():
    job = (EnvConfig("lift"), SEED + 1)
    _, a, _ = run_expert_episode((*job, 0.1))
    _, b, _ = run_expert_episode((*job, 0.1))
    _, clean, _ = run_expert_episode(job)
    assert a is not None and b is not None and clean is not None
    np.testing.assert_array_equal(a.actions, b.actions)
    for key in a.obs:
        np.testing.assert_array_equal(a.obs[key], b.obs[key])
    assert len(a.actions) != len(clean.actions) or not np.allclose(a.obs["robot0_eef_pos"], clean.obs["robot0_eef_pos"])


def _executed_gripper(commands, max_steps, seed=0):
    delay = demos.GripperDelay(np.array([6]), max_steps, np.random.default_rng(seed))
    out = []
    for c in commands:
        action = np.array([0.1] * 6 + [c])
        executed = delay(action, action + 0.5 * np.arange(7) / 7)  # pose dims pass through untouched
        assert np.allclose(executed[:6], (action + 0.5 * np.arange(7) / 7)[:6])
        out.append(executed[6])
    return np.array(out)


def test_gripper_delay_executes_each_change_late_by_at_most_its_bound():
    commands = [-1.0] * 5 + [1.0] * 20 + [-1.0] * 20
    for seed in range(20):
        executed = _executed_gripper(commands, max_steps=6, seed=seed)
        changes = np.flatnonzero(np.diff(np.sign(executed)))
        assert len(changes) == 2, "each command change is executed exactly once"
        lags = changes - np.array([4, 24])
        assert (0 <= lags).all() and (lags <= 6).all(), lags
    lags = {tuple(np.flatnonzero(np.diff(np.sign(_executed_gripper(commands, 6, s)))) - [4, 24])
            for s in range(20)}
    assert len(lags) > 3, "the lag is drawn per change, not fixed"
    assert (_executed_gripper(commands, max_steps=0) == np.array(commands)).all()


def test_gripper_delay_drops_a_change_the_expert_takes_back():
    dropped = 0
    for seed in range(10):
        executed = _executed_gripper([-1.0, 1.0, -1.0, -1.0, -1.0], max_steps=5, seed=seed)
        assert (executed[2:] == -1.0).all(), "once taken back, the change is never executed"
        dropped += executed[1] == -1.0
    assert dropped > 0, "a one-step blip to 'close' is dropped whenever its lag outlasts it"


def test_gripper_delay_comes_from_the_task_file_and_keys_the_demos_only_when_on():
    from fgbench.taskspec import get_task

    assert DemoConfig("lift").resolved().gripper_delay == get_task("lift").demos["gripper_delay"] > 0
    assert "gripper_delay" not in DemoConfig("can").hashed()
    assert demo_path(DemoConfig("lift", gripper_delay=3)) != demo_path(DemoConfig("lift", gripper_delay=4))
    assert demos.attempts_dir(DemoConfig("lift", gripper_delay=3)) \
        != demos.attempts_dir(DemoConfig("lift", gripper_delay=0))
