"""Demos -> policy -> rollouts on a tiny Lift setup (seconds, not minutes)."""

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fgbench import cache
from fgbench.data import load_rollouts
from fgbench.demos import DemoConfig, generate_demos, load_demos
from fgbench.errors import FgbenchError
from fgbench.hdf5io import validate
from fgbench.pipeline import policy_config
from fgbench.policy import BCPolicy, load_policy, train_policy
from fgbench.provenance import cpu
from fgbench.rollout import CollectConfig, collect

KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]


@pytest.fixture(scope="module")
def lift_demos(tmp_path_factory):
    path, stats = generate_demos(DemoConfig("lift", n=3), workers=1,
                                 out=tmp_path_factory.mktemp("demos") / "lift.hdf5")
    return path, stats


@pytest.fixture(scope="module")
def lift_policy(lift_demos, tmp_path_factory):
    path, _ = lift_demos
    config = policy_config("lift", "low_dim", steps=150, batch_size=64)
    result = train_policy(config, load_demos(path, KEYS, "train"), load_demos(path, KEYS, "valid"))
    return result, result.policy.save(tmp_path_factory.mktemp("policy") / "lift.pt")


def test_demos_are_successful_robomimic_episodes(lift_demos):
    path, stats = lift_demos
    summary = validate(path)
    assert summary["demos"] == 3 and summary["masks"] == {"train": 2, "valid": 1}
    assert stats["expert_successes"] == 3 and stats["expert_attempts"] >= 3
    for ep in load_demos(path, KEYS):
        assert ep.rewards[-1] == 1.0 and ep.dones[-1] == 1  # ends just after success
        assert np.all(np.abs(ep.actions) <= 1.0)


def test_policy_encode_decode_shapes_low_dim_and_image():
    config = policy_config("lift", "low_dim")
    dims = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
    stats = {k: (np.zeros(d), np.ones(d)) for k, d in dims.items()}
    policy = BCPolicy(config, dims, stats)
    obs = {k: torch.zeros(5, d) for k, d in dims.items()}
    h = policy.encode(obs)
    assert h.shape == (5, config.hidden_dim)
    a = policy.decode(h)
    assert a.shape == (5, 7) and torch.all(a.abs() <= 1)

    config = policy_config("lift", "image", conv_channels=(8, 8, 8))
    assert config.aux_keys == ("object",)  # a training-time target only
    dims = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
    policy = BCPolicy(config, dims, {k: (np.zeros(d), np.ones(d)) for k, d in dims.items()})
    obs = {k: torch.zeros(2, d) for k, d in dims.items() if k != "object"}
    obs.update({k: torch.randint(0, 255, (2, 84, 84, 3), dtype=torch.uint8) for k in config.image_keys})
    assert config.image_keys == ("agentview_image", "robot0_eye_in_hand_image")
    assert policy.encode(obs).shape == (2, config.hidden_dim)
    assert policy.decode(policy.encode(obs)).shape == (2, 7)


def test_privileged_obs_recomputed_from_the_states_match_the_recorded_ones(lift_demos):
    from fgbench.demos import add_privileged_obs

    episodes = load_demos(lift_demos[0], KEYS)
    recorded = [ep.obs.pop("object") for ep in episodes]
    add_privileged_obs("lift", episodes, ("object",))
    for ep, obs in zip(episodes, recorded):
        np.testing.assert_array_equal(ep.obs["object"][0], obs[0])
        # robosuite samples its observables after mj_step, whose body poses are those of the state
        # before the last substep's integration: sub-millimetre lag while the cube settles
        np.testing.assert_allclose(ep.obs["object"], obs, atol=2e-3)
    with pytest.raises(FgbenchError, match="not low-dim obs keys"):
        add_privileged_obs("lift", episodes, ("cube_pose",))


def _blob_episodes(n_episodes: int, seed: int) -> list:
    """Image episodes whose 'object' (x, y) is where a bright blob sits in the agentview image and
    which the proprioception says nothing about."""
    from fgbench.hdf5io import Episode

    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        T = 20
        xy = rng.uniform(0.15, 0.85, (T, 2))
        img = np.zeros((T, 84, 84, 3), np.uint8)
        for t, (x, y) in enumerate((xy * 84).astype(int)):
            img[t, y - 5:y + 5, x - 5:x + 5] = 255
        obs = {"robot0_eef_pos": rng.normal(size=(T, 3)), "robot0_eef_quat": rng.normal(size=(T, 4)),
               "robot0_gripper_qpos": rng.normal(size=(T, 2)), "agentview_image": img,
               "robot0_eye_in_hand_image": np.zeros_like(img), "object": xy}
        episodes.append(Episode(obs=obs, actions=np.zeros((T, 7)), rewards=np.zeros(T), dones=np.zeros(T),
                                states=np.zeros((T, 1))))
    return episodes


def test_the_auxiliary_loss_makes_the_keypoints_locate_the_object_and_stays_out_of_the_policy(tmp_path):
    config = policy_config("lift", "image", conv_channels=(8, 8, 8), steps=300, batch_size=32, shift_augment=0,
                           hidden_dim=16, encoder_sizes=(32,), decoder_sizes=(32,), lr_schedule="constant")
    torch.set_num_threads(1)
    result = train_policy(config, _blob_episodes(12, 0), _blob_episodes(4, 1))
    # image training flushes denormals (they made it 7x slower) and gives the process back unflushed
    assert (torch.tensor([1e-40]) * 1.0).item() != 0.0
    aux = [h["valid_aux_loss"] for h in result.history]
    # standardised MSE on held-out episodes: 1 - R^2 of the blob's position predicted from keypoints
    assert aux[-1] < 0.3 and aux[-1] < aux[0]
    # the head is training-only: acting needs no privileged state, and the checkpoint round-trips it
    obs = {k: v[0] for k, v in _blob_episodes(1, 2)[0].obs.items() if k != "object"}
    action, h = result.policy.act(obs)
    assert action.shape == (7,) and h.shape == (16,)
    loaded = load_policy(result.policy.save(tmp_path / "aux.pt"))
    np.testing.assert_array_equal(loaded.act(obs)[1], h)
    with pytest.raises(FgbenchError, match="lack the auxiliary target"):
        episodes = _blob_episodes(2, 3)
        for ep in episodes:
            del ep.obs["object"]
        train_policy(config, episodes, [])


def test_image_training_repeats_exactly_at_a_fixed_thread_count():
    """Two trainings of one image recipe give the same weights on one machine at one torch thread
    count (so a policy's row repeats there; 1 and 2 threads differ by ~1e-3 after 150 steps), and the
    result says how many threads it used."""
    config = policy_config("lift", "image", conv_channels=(8, 8, 8), steps=30, batch_size=16, hidden_dim=16,
                           encoder_sizes=(32,), decoder_sizes=(32,))
    train, valid = _blob_episodes(6, 0), _blob_episodes(2, 1)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        first, second = [train_policy(config, train, valid) for _ in range(2)]
    finally:
        torch.set_num_threads(before)
    assert first.threads == second.threads == 2
    assert all(torch.equal(first.policy.state_dict()[k], v) for k, v in second.policy.state_dict().items())


def test_training_fits_the_demos_and_checkpoint_round_trips(lift_policy, lift_demos, tmp_path):
    result, path = lift_policy
    assert result.history[-1]["train_loss"] < result.history[0]["train_loss"]
    assert result.policy.save(tmp_path / "again.pt").read_bytes() == path.read_bytes()  # same weights, same bytes
    loaded = load_policy(path)
    ep = load_demos(lift_demos[0], KEYS)[0]
    obs = {k: ep.obs[k][3] for k in KEYS}
    np.testing.assert_allclose(loaded.act(obs)[0], result.policy.act(obs)[0], rtol=0, atol=0)


def test_bad_checkpoints_fail_clearly(tmp_path):
    with pytest.raises(FgbenchError, match="does not exist"):
        load_policy(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(FgbenchError, match="not a readable fgbench policy checkpoint"):
        load_policy(tmp_path / "junk.pt")


@pytest.fixture(scope="module")
def short_rollouts(lift_policy, tmp_path_factory):
    _, policy_path = lift_policy
    config = CollectConfig("lift", n=2, seed=7, horizon=25, record_frames=True)
    out = tmp_path_factory.mktemp("rollouts")
    return policy_path, config, collect(policy_path, config, workers=1, out=out / "a.hdf5")


def test_rollout_features_are_the_policy_hidden_state_and_action(short_rollouts):
    policy_path, _, path = short_rollouts
    policy = load_policy(policy_path)
    for rollout in load_rollouts(path):
        assert len(rollout) == 25  # fixed length: runs to the horizon
        obs = {k: torch.as_tensor(v) for k, v in rollout.obs.items()}
        with torch.no_grad():
            h = policy.encode(obs).numpy()
            a = policy.decode(torch.as_tensor(h)).numpy()
        # one step at a time there, a batch here: float32 sums in another order differ by a few ulps
        np.testing.assert_allclose(rollout.features[:, :policy.config.hidden_dim], h, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(rollout.features[:, policy.config.hidden_dim:], a, rtol=1e-5, atol=1e-5)
        assert rollout.frames.shape == (25, 84, 84, 3) and rollout.frames.dtype == np.uint8
        assert rollout.meta["variant"] == "in_domain" and rollout.seed in (7, 8)
    from fgbench.hdf5io import read_dataset

    for ep in read_dataset(path):  # the stored actions are the decoded ones
        np.testing.assert_allclose(ep.actions[:, :7],
                                   load_rollouts(path)[int(ep.attrs["seed"]) - 7].features[:, -7:], atol=1e-5)


def test_collection_is_deterministic_across_runs_worker_counts_and_checkouts(short_rollouts, tmp_path):
    policy_path, config, first = short_rollouts
    elsewhere = tmp_path / "another" / "checkout" / Path(policy_path).name  # the same policy in another folder
    elsewhere.parent.mkdir(parents=True)
    shutil.copy(policy_path, elsewhere)
    again = collect(elsewhere, config, workers=2, out=tmp_path / "b.hdf5")
    # byte for byte: no timestamps, wall-clock seconds (those go in its cache record) or absolute paths in the file
    assert again.read_bytes() == first.read_bytes()
    assert len(cache.measured(again, "episode_seconds")) == config.n
    for a, b in zip(load_rollouts(first), load_rollouts(again)):
        np.testing.assert_array_equal(a.features, b.features)
        np.testing.assert_array_equal(a.frames, b.frames)
        assert a.success == b.success


def test_collect_rejects_a_policy_of_another_task(short_rollouts, tmp_path):
    policy_path, _, _ = short_rollouts
    with pytest.raises(FgbenchError, match="is a lift/low_dim policy, not can/low_dim"):
        collect(policy_path, CollectConfig("can", n=1), workers=1, out=tmp_path / "x.hdf5")


def test_policy_evaluation_keeps_each_variant_it_finished(lift_policy, monkeypatch):
    import pandas as pd

    from fgbench import pipeline
    from fgbench.results import results_dir

    real_collect = pipeline.collect

    def collect_then_stop(policy_path, config, workers=None):
        if config.variant == "ood_position":  # the run is stopped during its second variant
            raise KeyboardInterrupt
        return real_collect(policy_path, config, workers=workers)

    monkeypatch.setattr(pipeline, "collect", collect_then_stop)
    with pytest.raises(KeyboardInterrupt):
        pipeline.evaluate_policy(lift_policy[1], "lift", "low_dim", ["in_domain", "ood_position"], n=1, workers=1)
    rows = pd.read_csv(results_dir() / "policies.csv")
    assert rows[["task", "modality", "variant", "rollouts"]].values.tolist() == [["lift", "low_dim", "in_domain", 1]]


def test_policy_config_rejects_bad_schedules_and_selection_and_keeps_old_cache_keys():
    with pytest.raises(FgbenchError, match="lr_schedule"):
        policy_config("lift", "low_dim", lr_schedule="linear")
    with pytest.raises(FgbenchError, match="select_every must be an integer >= 0"):
        policy_config("lift", "low_dim", select_every=-100)
    with pytest.raises(FgbenchError, match="select_rollouts"):
        policy_config("lift", "low_dim", select_every=100, select_rollouts=0)
    # policies cached before these options existed keep their keys while the options are off
    plain = policy_config("lift", "low_dim").hashed()
    assert not {"lr_schedule", "select_every", "select_candidates", "select_rollouts"} & set(plain)
    assert policy_config("lift", "low_dim", lr_schedule="cosine").hashed()["lr_schedule"] == "cosine"
    # candidates count back from the last step, so a shorter run keeps only the ones it reaches
    assert policy_config("lift", "image").candidate_steps == (4000, 5000, 6000)  # lift's task file
    assert policy_config("lift", "image", steps=1500).candidate_steps == (500, 1500)
    assert policy_config("lift", "image", steps=300).candidate_steps == (300,)


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_training_keeps_candidate_weights_and_the_cosine_schedule_ends_near_zero(lift_demos, schedule):
    path, _ = lift_demos
    config = policy_config("lift", "low_dim", steps=40, batch_size=32, select_every=1, select_candidates=2,
                           lr_schedule=schedule)
    result = train_policy(config, load_demos(path, KEYS, "train"), [])
    assert sorted(result.candidates) == [39, 40]
    final, before = result.policy.state_dict(), result.candidates[39]["state_dict"]
    assert all(torch.equal(final[k], v) for k, v in result.candidates[40]["state_dict"].items())
    # the last step's update: Adam moves weights by ~lr, and cosine's lr at the last step is ~lr/160
    moved = max((final[k] - v).abs().max().item() for k, v in before.items())
    assert (moved < 1e-4) if schedule == "cosine" else (moved > 3e-4)


def test_checkpoint_selection_keeps_the_most_successful_candidate_and_guards_its_seeds(lift_demos, monkeypatch):
    """Selection rolls out every candidate on the selection seeds (real rollouts here), keeps the
    best, records it in the checkpoint and the policies table, and refuses evaluation on its seeds."""
    import json

    import pandas as pd

    from fgbench import pipeline
    from fgbench.results import results_dir

    calls = []
    real_load = pipeline.load_rollouts

    def rigged(path, with_frames=True):  # the step-50 candidate "succeeds" once; the rollouts are real
        rollouts = real_load(path, with_frames=with_frames)
        calls.append((path.name, [r.seed for r in rollouts], len(rollouts[0])))
        for r in rollouts:
            r.success = path.name == "step50.hdf5"
        return rollouts

    monkeypatch.setattr(pipeline, "load_rollouts", rigged)
    monkeypatch.setattr(pipeline, "ensure_demos", lambda *a, **k: lift_demos[0])
    path = pipeline.ensure_policy("lift", "low_dim", n_demos=3, workers=1, steps=100, batch_size=32,
                                  select_every=50, select_rollouts=1)
    assert calls == [("step50.hdf5", [500_000], calls[0][2]), ("step100.hdf5", [500_000], calls[1][2])]
    assert not any(p.name.startswith(".") for p in path.parent.iterdir())  # the candidates' scratch is gone
    policy = load_policy(path)
    assert policy.extra["selected_step"] == 50 and policy.extra["selection_seeds"] == "500000-500000"
    history = {h["step"]: h["valid_loss"] for h in json.loads(policy.extra["history"])}
    assert policy.extra["valid_loss"] == history[50] != history[100]  # the selected weights' loss

    # the saved weights are the step-50 candidate's: retraining to step 50 alone reproduces them
    config = policy_config("lift", "low_dim", steps=50, batch_size=32)
    early = train_policy(config, load_demos(lift_demos[0], KEYS, "train"), load_demos(lift_demos[0], KEYS, "valid"))
    assert all(torch.equal(early.policy.state_dict()[k], v) for k, v in policy.state_dict().items())

    with pytest.raises(FgbenchError, match="overlap the seeds 500000-500000"):
        pipeline.evaluate_policy(path, "lift", "low_dim", ["in_domain"], n=1, seed=500_000, workers=1)
    monkeypatch.setattr(pipeline, "load_rollouts", real_load)
    pipeline.evaluate_policy(path, "lift", "low_dim", ["in_domain"], n=1, workers=1)
    table = pd.read_csv(results_dir() / "policies.csv")
    row = table[(table.task == "lift") & (table.modality == "low_dim") & (table.variant == "in_domain")].iloc[0]
    assert row.selected_step == 50 and row.selection_rollouts == "50:1/1 100:0/1"
    assert row.train_threads == policy.extra["train_threads"] >= 1 and row.train_cpu == row.cpu == cpu()
