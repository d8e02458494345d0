"""Action chunks (fgbench.policy, `action_chunk`): ACT's chunking with temporal ensembling. A chunked
BC-RNN's rollouts are checked in tests/test_bc_rnn.py."""

import math

import numpy as np
import pytest
import torch

from fgbench import cache
from fgbench.errors import FgbenchError
from fgbench.hdf5io import Episode
from fgbench.pipeline import policy_config
from fgbench.policy import POLICY_CLASSES, _chunk_targets, load_policy, train_policy

DIMS = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
KEYS = list(DIMS)
CLASSES = {"bc": dict(hidden_dim=16, encoder_sizes=(32,), decoder_sizes=()),
           "bc_rnn": dict(policy_class="bc_rnn", hidden_dim=16, seq_len=4)}


def _config(policy_class, **overrides):
    return policy_config("lift", "low_dim", **{**CLASSES[policy_class], **overrides})


def _random_policy(policy_class, seed=0, **overrides):
    config = _config(policy_class, **overrides)
    torch.manual_seed(seed)
    stats = {k: (np.zeros(d), np.ones(d)) for k, d in DIMS.items()}
    return POLICY_CLASSES[config.policy_class](config, DIMS, stats).eval()


def _stream(policy, obs):
    policy.reset()
    steps = [policy.act({k: v[t] for k, v in obs.items()}) for t in range(len(obs["object"]))]
    return np.stack([a for a, _ in steps]), np.stack([h for _, h in steps])


def _episode(rng, length):
    return {k: rng.normal(size=(length, d)) for k, d in DIMS.items()}


@pytest.mark.parametrize("policy_class", ["bc", "bc_rnn"])
def test_a_chunked_policy_executes_acts_temporal_ensemble_and_streams_like_its_batched_pass(policy_class):
    k, decay = 3, 0.5  # a large decay, so a wrong weighting shows
    policy, rng = _random_policy(policy_class, action_chunk=k, chunk_decay=decay), np.random.default_rng(0)
    obs = _episode(rng, 9)
    actions, hs = _stream(policy, obs)
    h, a = policy.episode_features({key: torch.as_tensor(v) for key, v in obs.items()})
    np.testing.assert_allclose(hs, h.numpy(), atol=1e-6)
    np.testing.assert_allclose(actions, a.numpy(), atol=1e-6)
    # by hand: step t averages what steps t, t-1, ..., t-k+1 predicted for it, weighted exp(decay x age)
    with torch.no_grad():
        chunks = policy._chunk(torch.as_tensor(hs)).numpy()  # (T, k, A)
    for t in range(9):
        ages = range(min(k, t + 1))
        weights = np.array([math.exp(decay * age) for age in ages])
        expected = sum(w * chunks[t - age, age] for w, age in zip(weights, ages)) / weights.sum()
        np.testing.assert_allclose(actions[t], expected, atol=1e-6)
    np.testing.assert_allclose(actions[0], chunks[0, 0], atol=1e-7)  # the first step has only its own
    assert not np.allclose(actions[5], chunks[5, 0], atol=1e-3)  # later steps are not their own prediction
    # a new episode forgets the last one's chunks
    np.testing.assert_array_equal(_stream(policy, obs)[0], actions)


def test_chunk_targets_are_each_steps_next_k_actions_with_the_last_repeated():
    actions = torch.arange(5.0)[:, None] * torch.ones(1, 2)  # step t's action is (t, t)
    targets = _chunk_targets(actions, 3)
    assert targets.shape == (5, 3, 2)
    np.testing.assert_array_equal(targets[:, :, 0].numpy(), [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4], [4, 4, 4]])
    assert _chunk_targets(actions, 1) is actions


def _lagged_episodes(rng, n, lag, length=30):
    """a_t = tanh(object_{t - lag}[0]): unknowable from the current observation alone, but the
    chunk predicted `lag` steps earlier saw it."""
    episodes = []
    for _ in range(n):
        obs = _episode(rng, length)
        actions = np.zeros((length, 7))
        actions[lag:, 0] = np.tanh(obs["object"][:-lag, 0])
        episodes.append(Episode(obs=obs, actions=actions, rewards=np.zeros(length), dones=np.zeros(length),
                                states=np.zeros((length, 1))))
    return episodes


def test_chunks_train_on_the_next_k_actions_and_repeat_bit_for_bit_at_a_fixed_thread_count():
    rng = np.random.default_rng(1)
    train, valid = _lagged_episodes(rng, 16, lag=2), _lagged_episodes(rng, 4, lag=2)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        config = _config("bc", action_chunk=3, steps=400, batch_size=64, hidden_dim=32, encoder_sizes=(64,))
        first, second = (train_policy(config, train, valid) for _ in range(2))
    finally:
        torch.set_num_threads(before)
    assert all(torch.equal(first.policy.state_dict()[k], v) for k, v in second.policy.state_dict().items())
    assert {"valid_loss", "train_loss"} <= set(first.history[-1])
    # the chunk's last element predicts a_{t+2} = tanh(object_t[0]), which this memoryless policy
    # sees; its first element predicts a_t, which it cannot (its floor: the variance, ~0.4 / 7 dims)
    obs = {k: torch.as_tensor(np.concatenate([ep.obs[k] for ep in valid])) for k in KEYS}
    with torch.no_grad():
        chunks = first.policy._chunk(first.policy.encode(obs)).numpy()
    targets = np.concatenate([_chunk_targets(torch.as_tensor(ep.actions), 3).numpy() for ep in valid])
    ends = np.cumsum([len(ep.actions) for ep in valid]) - 1
    inside = np.ones(len(targets), bool)
    for end in ends:  # leave out the steps whose targets are padding
        inside[end - 1:end + 1] = False
    err = ((chunks - targets) ** 2)[inside].mean(axis=(0, 2))
    assert err[2] < 0.25 * err[0], err


def test_head_config_keys_and_their_errors(tmp_path):
    plain = policy_config("lift", "low_dim")
    assert not {"action_chunk", "chunk_decay"} & set(plain.hashed())  # cached policies keep their keys
    chunked = policy_config("lift", "low_dim", action_chunk=4)
    assert chunked.hashed()["action_chunk"] == 4
    assert cache.config_hash(chunked.hashed()) != cache.config_hash(plain.hashed())
    with pytest.raises(FgbenchError, match="action_chunk must be an integer >= 1"):
        policy_config("lift", "low_dim", action_chunk=0)
    # a checkpoint keeps its head
    policy = _random_policy("bc_rnn", action_chunk=3)
    loaded = load_policy(policy.save(tmp_path / "chunked.pt"))
    assert loaded.config.action_chunk == 3
    obs = _episode(np.random.default_rng(3), 6)
    np.testing.assert_array_equal(_stream(loaded, obs)[0], _stream(policy, obs)[0])
