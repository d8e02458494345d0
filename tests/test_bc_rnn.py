"""BC-RNN (fgbench.policy.BCRNNPolicy): its state at run time, its training, its rollouts."""

import h5py
import numpy as np
import pytest
import torch

from fgbench import cache
from fgbench.data import load_rollouts
from fgbench.demos import DemoConfig, generate_demos, load_demos
from fgbench.errors import FgbenchError
from fgbench.hdf5io import Episode
from fgbench.pipeline import policy_config
from fgbench.policy import BCPolicy, BCRNNPolicy, load_policy, train_policy
from fgbench.rollout import CollectConfig, collect

DIMS = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
KEYS = list(DIMS)


def _tiny(**overrides):
    return policy_config("lift", "low_dim", **{"policy_class": "bc_rnn", "hidden_dim": 16, "seq_len": 4, **overrides})


def _random_policy(seed=0, **overrides):
    torch.manual_seed(seed)
    return BCRNNPolicy(_tiny(**overrides), DIMS, {k: (np.zeros(d), np.ones(d)) for k, d in DIMS.items()}).eval()


def _episode(rng, length):
    return {k: rng.normal(size=(length, d)) for k, d in DIMS.items()}


def _stream(policy, obs):
    policy.reset()
    steps = [policy.act({k: v[t] for k, v in obs.items()}) for t in range(len(obs["robot0_eef_pos"]))]
    return np.stack([a for a, _ in steps]), np.stack([h for _, h in steps])


def test_the_state_is_carried_between_steps_and_reset_at_the_episode_start_and_every_seq_len():
    policy, rng = _random_policy(), np.random.default_rng(0)
    obs = _episode(rng, 11)  # windows of 4: steps 0-3, 4-7, 8-10
    actions, hs = _stream(policy, obs)
    # the batched pass over the episode (what re-encoding a rollout uses) is the stream, step by step
    h, a = policy.episode_features({k: torch.as_tensor(v) for k, v in obs.items()})
    np.testing.assert_allclose(hs, h.numpy(), atol=1e-6)
    np.testing.assert_allclose(actions, a.numpy(), atol=1e-6)
    # from a zero state, one step: h of steps 0, 4 and 8; every other step depends on what came before
    fresh = policy.encode({k: torch.as_tensor(v) for k, v in obs.items()}).detach().numpy()
    for t in range(11):
        same = np.allclose(hs[t], fresh[t], atol=1e-6)
        assert same == (t % 4 == 0), t
    # the policy's class keeps state: a second episode after reset starts as the first did
    again, _ = _stream(policy, obs)
    np.testing.assert_array_equal(again, actions)
    policy.act({k: v[0] for k, v in obs.items()})  # one step more, without reset ...
    assert not np.allclose(policy.act({k: v[1] for k, v in obs.items()})[1], hs[0])


def _memory_episodes(rng, n, length=30):
    """The action is the previous step's object[0]: only a policy that remembers can fit it."""
    episodes = []
    for _ in range(n):
        obs = _episode(rng, length)
        actions = np.zeros((length, 7))
        actions[1:, 0] = np.tanh(obs["object"][:-1, 0])
        episodes.append(Episode(obs=obs, actions=actions, rewards=np.zeros(length), dones=np.zeros(length),
                                states=np.zeros((length, 1))))
    return episodes


def test_training_uses_the_recurrence_and_repeats_bit_for_bit_at_a_fixed_thread_count():
    rng = np.random.default_rng(1)
    train, valid = _memory_episodes(rng, 12), _memory_episodes(rng, 4)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        config = _tiny(steps=300, batch_size=32, hidden_dim=32)
        first, second = (train_policy(config, train, valid) for _ in range(2))
        mlp = train_policy(policy_config("lift", "low_dim", steps=300, batch_size=32 * 4, hidden_dim=32,
                                         encoder_sizes=(64,), decoder_sizes=(64,)), train, valid)
    finally:
        torch.set_num_threads(before)
    assert isinstance(first.policy, BCRNNPolicy) and isinstance(mlp.policy, BCPolicy)
    assert all(torch.equal(first.policy.state_dict()[k], v) for k, v in second.policy.state_dict().items())
    # the action is a function of the previous observation: the LSTM fits it, the MLP cannot
    # (its floor is the variance of the remembered dim, ~0.05 of the 7-dim mean squared error)
    assert first.valid_loss < 0.5 * mlp.valid_loss, (first.valid_loss, mlp.valid_loss)


def test_bc_rnn_config_keys_and_checkpoints():
    plain, rnn = policy_config("lift", "low_dim"), policy_config("lift", "low_dim", policy_class="bc_rnn")
    assert "policy_class" not in plain.hashed() and "seq_len" not in plain.hashed()  # old MLP keys stay
    assert rnn.hashed()["policy_class"] == "bc_rnn" and rnn.hidden_dim == 256 and rnn.decoder_sizes == ()
    assert cache.config_hash(rnn.hashed()) != cache.config_hash(plain.hashed())
    with pytest.raises(FgbenchError, match="policy_class 'gmm'"):
        policy_config("lift", "low_dim", policy_class="gmm")


def test_image_bc_rnn_streams_like_its_batched_pass(tmp_path):
    config = policy_config("lift", "image", policy_class="bc_rnn", conv_channels=(8, 8, 8), hidden_dim=16, seq_len=3)
    dims = {k: d for k, d in DIMS.items()}
    torch.manual_seed(0)
    policy = BCRNNPolicy(config, dims, {k: (np.zeros(d), np.ones(d)) for k, d in dims.items()}).eval()
    rng = np.random.default_rng(2)
    obs = {k: rng.normal(size=(7, d)) for k, d in DIMS.items() if k != "object"}
    for cam in config.image_keys:
        obs[cam] = rng.integers(0, 255, (7, 84, 84, 3), dtype=np.uint8)
    actions, hs = _stream(policy, obs)
    h, a = policy.episode_features({k: torch.as_tensor(v) for k, v in obs.items()})
    np.testing.assert_allclose(hs, h.numpy(), atol=1e-5)
    loaded = load_policy(policy.save(tmp_path / "rnn.pt"))
    assert isinstance(loaded, BCRNNPolicy)
    np.testing.assert_array_equal(_stream(loaded, obs)[0], actions)


@pytest.fixture(scope="module")
def lift_demos(tmp_path_factory):
    path, _ = generate_demos(DemoConfig("lift", n=3), workers=1, out=tmp_path_factory.mktemp("demos") / "lift.hdf5")
    return path


@pytest.fixture(scope="module", params=[1, 4], ids=["one_action", "chunks_of_4"])
def rnn_rollouts(request, lift_demos, tmp_path_factory):
    config = _tiny(steps=60, batch_size=16, action_chunk=request.param)
    result = train_policy(config, load_demos(lift_demos, KEYS, "train"), load_demos(lift_demos, KEYS, "valid"))
    policy_path = result.policy.save(tmp_path_factory.mktemp("rnn") / "lift-rnn.pt")
    rollouts = CollectConfig("lift", n=2, seed=3, horizon=13, record_frames=False)
    out = tmp_path_factory.mktemp("rnn-rollouts")
    return policy_path, rollouts, collect(policy_path, rollouts, workers=1, out=out / "a.hdf5")


def test_a_tiny_bc_rnn_rolls_out_and_its_stored_features_are_its_state(rnn_rollouts, tmp_path):
    """Also with action chunks (fgbench.policy, `action_chunk`): a is then the executed ensemble,
    and the rollout records each step's chunk (what STAC compares) and the gripper's action dim."""
    policy_path, config, path = rnn_rollouts
    policy = load_policy(policy_path)
    rollouts = load_rollouts(path, with_frames=False)
    with h5py.File(path) as f:
        executed = [f["data"][demo]["actions"][()] for demo in sorted(f["data"])]
    for rollout, actions in zip(rollouts, executed, strict=True):
        assert len(rollout) == 13
        h, a = policy.episode_features({k: torch.as_tensor(v) for k, v in rollout.obs.items()})
        np.testing.assert_allclose(rollout.features[:, :16], h.numpy(), atol=1e-5)
        np.testing.assert_allclose(rollout.features[:, 16:], a.numpy(), atol=1e-5)
        np.testing.assert_allclose(actions, a.numpy(), atol=1e-5)  # no disturbance: a is what ran
        if policy.config.action_chunk == 1:
            assert rollout.action_chunks is None and rollout.gripper_dims is None
        else:
            with torch.no_grad():
                np.testing.assert_allclose(rollout.action_chunks, policy._chunk(h).numpy(), atol=1e-5)
            assert rollout.action_chunks.shape == (13, 4, 7) and rollout.gripper_dims == (6,)
    # two workers (each policy reset per episode) give the same file byte for byte
    again = collect(policy_path, config, workers=2, out=tmp_path / "b.hdf5")
    assert again.read_bytes() == path.read_bytes()
