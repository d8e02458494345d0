import numpy as np
import pytest
import torch

from fgbench.baselines.failguard import ABLATIONS, FailGuard, FailGuardConfig, FailGuardNet
from fgbench.baselines.failguard.detector import _Trajectories
from fgbench.data import Rollout
from fgbench.errors import FgbenchError

TINY = dict(hidden_dim=16, layers=1, heads=2, ffn_dim=32, window=6, steps=30, eval_every=10, batch_size=8, lr=1e-3,
            negatives_per_positive=2)


def _rollouts(n, length=40, dim=6, success=True, seed=0):
    rng = np.random.default_rng(seed)
    scale = np.linspace(0.2, 3.0, dim)  # dimensions of very different spread
    return [Rollout(features=np.cumsum(rng.normal(size=(length, dim)), 0) * scale, success=success,
                    action_dim=2) for _ in range(n)]


def test_negatives_use_each_trajectory_s_own_per_dimension_variance():
    cfg = FailGuardConfig(**TINY)
    feats = [np.random.default_rng(i).normal(size=(300, 4)) * np.array([0.1, 1.0, 3.0, 0.0]) for i in range(2)]
    trajs = _Trajectories(feats, [0, 0], cfg, k_hidden=2)
    x, last, traj, end = trajs.sample(4000, np.random.default_rng(0))
    neg = trajs.augment(x, last, traj, end, 3, torch.Generator().manual_seed(0))
    noise = (neg - x[:, None])  # (n, c, W, D)
    valid = (torch.arange(cfg.window)[None] <= last[:, None])
    for j in range(2):
        sel = (traj == j)[:, None] & valid
        eps = noise.permute(0, 2, 1, 3)[sel].reshape(-1, 4)  # every noisy step of trajectory j
        expected = torch.as_tensor(feats[j]).float().std(0, unbiased=False)
        np.testing.assert_allclose(eps.std(0).numpy(), expected.numpy(), rtol=0.05, atol=1e-6)
        assert abs(eps.mean(0)).max() < 0.05 * expected.max()
    assert (neg.permute(0, 2, 1, 3)[~valid] == 0).all()


@pytest.mark.parametrize("kind", ["uniform", "laplace"])
def test_other_noise_shapes_keep_the_trajectory_variance(kind):
    cfg = FailGuardConfig(**TINY, noise=kind)
    feats = [np.random.default_rng(0).normal(size=(500, 3)) * np.array([0.5, 1.0, 2.0])]
    trajs = _Trajectories(feats, [0], cfg, k_hidden=3)
    x, last, traj, end = trajs.sample(3000, np.random.default_rng(1))
    eps = (trajs.augment(x, last, traj, end, 2, torch.Generator().manual_seed(1)) - x[:, None])
    valid = (torch.arange(cfg.window)[None] <= last[:, None])
    eps = eps.permute(0, 2, 1, 3)[valid].reshape(-1, 3)
    np.testing.assert_allclose(eps.std(0).numpy(), feats[0].std(0), rtol=0.06)


@pytest.mark.parametrize("kind", ["uniform", "laplace", "trajectory"])
def test_noise_stays_finite_when_the_uniform_draw_is_zero(kind, monkeypatch):
    """torch.rand returns 0 about once in 2^24 draws: the lift ablation's laplace fits of seeds 1
    and 2 met one, and an infinite negative made every score NaN."""
    cfg = FailGuardConfig(**TINY, noise=kind)
    trajs = _Trajectories([np.random.default_rng(0).normal(size=(50, 3))], [0], cfg, k_hidden=3)
    x, last, traj, end = trajs.sample(20, np.random.default_rng(0))
    monkeypatch.setattr(torch, "rand", lambda shape, generator=None: torch.zeros(shape))
    assert torch.isfinite(trajs.augment(x, last, traj, end, 2, torch.Generator().manual_seed(0))).all()


def test_noise_on_hidden_state_only_leaves_actions_clean():
    cfg = FailGuardConfig(**TINY, augment_actions=False)
    trajs = _Trajectories([np.random.default_rng(0).normal(size=(50, 5))], [0], cfg, k_hidden=3)
    x, last, traj, end = trajs.sample(100, np.random.default_rng(0))
    eps = trajs.augment(x, last, traj, end, 2, torch.Generator().manual_seed(0)) - x[:, None]
    assert eps[..., 3:].abs().max() == 0 and eps[..., :3].abs().max() > 0


def test_causal_mask_future_steps_cannot_change_earlier_outputs():
    torch.manual_seed(0)
    net = FailGuardNet(6, FailGuardConfig(**TINY)).eval()
    x = torch.randn(1, 6, 6)
    y = x.clone()
    y[0, 4:] += 10.0  # change only the last two steps
    with torch.no_grad():
        a, b = net.embed_all(x), net.embed_all(y)
    torch.testing.assert_close(a[0, :4], b[0, :4])
    assert not torch.allclose(a[0, 4:], b[0, 4:])


@pytest.fixture(scope="module")
def fitted():
    det = FailGuard(seed=0, **TINY)
    det.fit(_rollouts(6))
    return det


def test_streaming_equals_batch_scoring(fitted):
    rollout = _rollouts(1, length=25, seed=9)[0]
    batch = fitted.score(rollout)
    fitted.reset()
    stream = np.array([fitted.step(f) for f in rollout.frames_iter()])
    np.testing.assert_allclose(batch, stream, atol=1e-5)
    assert batch.shape == (25,) and np.all((batch >= 0) & (batch <= 1))


def test_online_path_is_traced_and_survives_pickling(fitted):
    import pickle

    rollout = _rollouts(1, length=25, seed=10)[0]
    fitted.reset()
    assert isinstance(fitted._online, torch.jit.ScriptModule)  # the fast control-loop path is in use
    clone = pickle.loads(pickle.dumps(fitted))
    assert getattr(clone, "_online", None) is None  # not pickled; traced again on reset
    clone.reset()
    stream = np.array([clone.step(f) for f in rollout.frames_iter()])
    # the eager module, window by window without padding: what step() computed before tracing
    with torch.no_grad():
        feats = torch.as_tensor(fitted._standardise(rollout.features.astype(np.float64)))
        eager = []
        for t in range(len(feats)):
            window = feats[max(0, t - fitted.cfg.window + 1) : t + 1][None]
            e, logit = fitted.net(window, torch.tensor([window.shape[1] - 1]))
            eager.append(float(fitted._score_embeddings(e, logit)[0]))
    np.testing.assert_allclose(stream, eager, atol=1e-5)


def test_later_steps_do_not_change_earlier_scores(fitted):
    a = _rollouts(1, length=20, seed=3)[0]
    b = Rollout(features=a.features.copy(), success=True)
    b.features[12:] += 50.0
    np.testing.assert_allclose(fitted.score(a)[:12], fitted.score(b)[:12], atol=1e-6)


def test_training_uses_only_training_successes_for_selection(fitted):
    assert fitted.history and all("valid_loss" in h for h in fitted.history)
    with pytest.raises(FgbenchError, match="at least 2 training successes"):
        FailGuard(**TINY).fit(_rollouts(1))


def test_wrong_feature_dimension_and_unfitted_use_fail_clearly(fitted):
    with pytest.raises(FgbenchError, match="trained on 6-d features, got 9-d"):
        fitted.score(Rollout(features=np.zeros((5, 9)), success=True))
    with pytest.raises(FgbenchError, match="not fitted"):
        FailGuard(**TINY).reset()


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_every_table4_ablation_trains_and_scores(name):
    train = _rollouts(5) + _rollouts(3, success=False, seed=5)
    config = {**TINY, **ABLATIONS[name], "steps": 10}
    det = FailGuard(seed=1, **config)
    oracle = FailGuard.traits(**config).needs_failures
    assert oracle == (name in ("all_trajectories", "mixed_data_oracle"))
    assert "needs_failures" not in vars(det)  # declared through traits(), not set per instance
    det.fit(train if oracle else [r for r in train if r.success])
    s = det.score(_rollouts(1, length=12, seed=7)[0])
    assert s.shape == (12,) and np.all(np.isfinite(s))


def test_invalid_configs_are_rejected():
    with pytest.raises(FgbenchError, match="noise 'pink' unknown"):
        FailGuard(noise="pink")
    with pytest.raises(FgbenchError, match="at least one loss term"):
        FailGuard(contrastive="none", use_bce=False)
    with pytest.raises(TypeError):
        FailGuard(hidden=3)


def test_a_trained_failguard_separates_noise_from_successes():
    """On held-out successes vs. strongly perturbed copies, scores must rank the perturbed higher."""
    train = _rollouts(8, seed=0)
    det = FailGuard(seed=0, **{**TINY, "steps": 300, "patience": 100, "batch_size": 32, "eval_every": 100})
    det.fit(train)
    test = _rollouts(4, seed=11)
    rng = np.random.default_rng(0)
    clean = [det.score(r).mean() for r in test]
    noisy = [det.score(Rollout(features=r.features + rng.normal(size=r.features.shape) * r.features.std(0) * 2,
                               success=False)).mean() for r in test]
    assert min(noisy) > max(clean)
