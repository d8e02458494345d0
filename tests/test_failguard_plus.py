"""failguard_plus: its negatives, start padding, distance term, model selection and kNN score; FailGuard's
early stopping survives NaN evaluations."""

import numpy as np
import pytest
import torch

from fgbench.baselines.failguard import FailGuard, FailGuardPlus, FailGuardPlusConfig
from fgbench.baselines.failguard.net import FailGuardNet
from fgbench.baselines.failguard.plus import _FullWindowNet, _PlusTrajectories
from fgbench.errors import FgbenchError
from fgbench.testing import synthetic_rollouts

TINY = dict(hidden_dim=16, layers=1, heads=2, ffn_dim=32, window=6, steps=20, eval_every=10, batch_size=8, lr=1e-3,
            negatives_per_positive=2)


def _trajectories(cfg, T=30, D=5, constant_dim=True, seed=0):
    f = torch.randn(T, D, generator=torch.Generator().manual_seed(seed))
    if constant_dim:
        f[:, 0] = 0.25  # episode-level context: constant within the trajectory
    return _PlusTrajectories([f.numpy()], [0], cfg, k_hidden=D - 1)


def _negatives(cfg, n=64, c=4, seed=0):
    traj = _trajectories(cfg)
    x, last, j, end = traj.sample(n, np.random.default_rng(seed))
    return x, traj.augment(x, last, j, end, c, torch.Generator().manual_seed(seed)) - x[:, None]


def test_between_trajectory_spread_perturbs_dimensions_constant_within_the_episode():
    _, eps = _negatives(FailGuardPlusConfig(offset_fraction=0.0, scale_max=1.0, between_spread=1.0))
    assert 0.8 < float(eps[..., 0].std()) < 1.2  # σ_traj = 0 there: the spread over successes (1) remains
    _, eps = _negatives(FailGuardPlusConfig(offset_fraction=0.0, scale_max=1.0, between_spread=0.0))
    assert float(eps[..., 0].abs().max()) == 0.0  # FailGuard's noise: nothing on that dimension


def test_offset_negatives_hold_one_draw_over_the_window_and_jitter_does_not():
    _, held = _negatives(FailGuardPlusConfig(offset_fraction=1.0))
    assert torch.allclose(held, held[:, :, :1].expand_as(held), atol=1e-5)  # x + noise - x: float32 rounding
    _, jitter = _negatives(FailGuardPlusConfig(offset_fraction=0.0))
    assert float((jitter[:, :, 1:] - jitter[:, :, :1]).abs().mean()) > 0.1


def test_noise_scales_spread_log_uniformly_up_to_scale_max():
    cfg = FailGuardPlusConfig(offset_fraction=1.0, between_spread=1.0, scale_max=8.0, negatives_per_positive=4)
    _, eps = _negatives(cfg, n=256)
    norms = eps[:, :, 0, 0].abs().flatten()  # |N(0, 1)| x scale on the constant dimension
    assert float(norms.max()) > 4.0 and float(torch.quantile(norms, 0.25)) < 1.0


def test_sparse_negatives_perturb_the_chosen_share_of_dimensions_and_never_none():
    cfg = FailGuardPlusConfig(dims_fraction=0.2, offset_fraction=1.0)
    _, eps = _negatives(cfg, n=256)
    touched = (eps[:, :, 0].abs() > 0).float()  # (n, c, D)
    assert bool((touched.sum(-1) >= 1).all())
    assert 0.15 < float(touched.mean()) < 0.4


def test_start_padding_makes_every_window_full_length():
    cfg = FailGuardPlusConfig(window=6, pad_start=True)
    traj = _trajectories(cfg)
    x, last, j, end = traj.sample(200, np.random.default_rng(1))
    assert bool((last == 5).all())
    early = int(np.flatnonzero(end.numpy() == 2)[0])
    f = traj.feats[0]
    assert torch.equal(x[early], torch.cat([f[:1].expand(3, -1), f[:3]]))


@pytest.mark.parametrize("layers", [1, 2])
def test_the_full_window_net_computes_the_full_nets_last_step_and_its_gradients(layers):
    cfg = FailGuardPlusConfig(**{**TINY, "layers": layers, "dropout": 0.0})
    torch.manual_seed(0)
    full, fast = FailGuardNet(5, cfg, squash=6.0), _FullWindowNet(5, cfg, squash=6.0)
    fast.load_state_dict(full.state_dict())
    x = 3 * torch.randn(7, cfg.window, 5, generator=torch.Generator().manual_seed(1))
    last = torch.full((7,), cfg.window - 1)
    for net in (full, fast):
        net.train()  # no dropout: the training graph, whose gradients must agree too
    (e_full, logit_full), (e_fast, logit_fast) = full(x, last), fast(x, last)
    assert torch.allclose(e_fast, e_full, atol=1e-5) and torch.allclose(logit_fast, logit_full, atol=1e-5)
    (e_full.square().sum() + logit_full.sum()).backward()
    (e_fast.square().sum() + logit_fast.sum()).backward()
    for (name, a), b in zip(full.named_parameters(), fast.parameters()):
        assert torch.allclose(b.grad, a.grad, atol=1e-4), name
    train = [r for r in synthetic_rollouts(seed=0, n=4, steps=12) if r.success]
    for pad_start, net_class in ((True, _FullWindowNet), (False, FailGuardNet)):  # short windows need every step
        det = FailGuardPlus(**TINY, pad_start=pad_start)
        det.fit(train)
        assert type(det.net) is net_class


def test_the_distance_term_makes_the_score_rise_with_distance():
    train = [r for r in synthetic_rollouts(seed=0, n=10, steps=30) if r.success]
    det = FailGuardPlus(seed=0, **TINY, distance_weight=1.0)
    det.fit(train)
    base = train[0]
    scores = []
    for k in (3.0, 100.0, 1000.0):
        shifted = base.features.copy()
        shifted[10:] += k * det.inputs.std.astype(np.float32)
        scores.append(det.score(type(base)(features=shifted, success=True, action_dim=base.action_dim)).max())
    assert scores[0] < scores[1] < scores[2]


def test_the_distance_term_adds_the_mahalanobis_distance_in_units_of_held_out_successes_maxima():
    from sklearn.covariance import LedoitWolf

    from fgbench.baselines.failguard.plus import NULL_FOLDS

    train = [r for r in synthetic_rollouts(seed=0, n=12, steps=30) if r.success]
    plain = FailGuardPlus(seed=0, **TINY, distance_weight=0.0)
    plain.fit(train)
    fused = FailGuardPlus(seed=0, **TINY, distance_weight=0.5)
    fused.fit(train)
    _, learned_null, distance_null = fused._distance
    # the nulls, brute force: each success scored against the other folds' successes only
    x = [fused.inputs.rollout(r).astype(np.float64) for r in train]
    e = [plain.embeddings(r)[0] for r in train]
    folds = np.arange(len(train)) % NULL_FOLDS
    learned, distance = [], []
    for j in range(len(train)):
        rest = [i for i in range(len(train)) if folds[i] != folds[j]]
        bank = np.concatenate([e[i][::2] for i in rest])
        bank /= np.linalg.norm(bank, axis=1, keepdims=True)
        z = e[j] / np.linalg.norm(e[j], axis=1, keepdims=True)
        learned.append((1 - np.sort(z @ bank.T, axis=1)[:, -5:].mean(1)).max())
        distance.append(np.sqrt(LedoitWolf().fit(np.concatenate([x[i] for i in rest])).mahalanobis(x[j])).max())
    assert learned_null == pytest.approx(np.median(learned), rel=1e-4)
    assert distance_null == pytest.approx(np.median(distance), rel=1e-6)
    # model selection never sees the term: the same net, and the score is the formula over it
    held_out = synthetic_rollouts(seed=1, n=1, steps=30)[0]
    f = fused.inputs.rollout(held_out).astype(np.float64)
    d = np.sqrt(LedoitWolf().fit(np.concatenate(x)).mahalanobis(f))
    np.testing.assert_allclose(fused.score(held_out), plain.score(held_out) / learned_null + 0.5 * d / distance_null,
                               rtol=1e-4, atol=1e-6)


def test_model_selection_on_held_out_trajectories_is_recorded():
    det = FailGuardPlus(seed=0, **TINY)
    det.fit([r for r in synthetic_rollouts(seed=0, n=10, steps=30) if r.success])
    assert all(0.0 <= h["valid_trajectory_auroc"] <= 1.0 for h in det.history)


def test_invalid_plus_configs_are_rejected():
    for bad in ({"offset_fraction": 1.5}, {"scale_min": 2.0, "scale_max": 1.0}, {"select_on": "luck"}, {"noise": "laplace"},
                {"use_bce": False}, {"score_on": "luck"}, {"knn_k": 0}, {"distance_weight": -1.0}):
        with pytest.raises(FgbenchError):
            FailGuardPlus(**bad)


def test_the_knn_score_is_the_cosine_distance_to_the_training_successes_window_bank():
    train = [r for r in synthetic_rollouts(seed=0, n=10, steps=30) if r.success]
    det = FailGuardPlus(seed=0, **TINY, knn_k=1, knn_stride=2, distance_weight=0.0)
    det.fit(train)
    assert len(det._bank) == sum((len(r) + 1) // 2 for r in train)
    embeddings, scores = det.embeddings(train[0])
    np.testing.assert_allclose(scores[::2], 0.0, atol=1e-5)  # those windows are in the bank
    held_out = synthetic_rollouts(seed=1, n=1, steps=30)[0]
    e, s = det.embeddings(held_out)
    z = e / np.linalg.norm(e, axis=1, keepdims=True)
    np.testing.assert_allclose(s, 1 - (z @ det._bank.numpy().T).max(1), atol=1e-5)
    head = FailGuardPlus(seed=0, **TINY, knn_k=1, score_on="head", distance_weight=0.0)
    head.fit(train)
    assert head._bank is None and not np.allclose(head.score(held_out), s)


def test_failguard_keeps_its_last_weights_when_every_evaluation_is_nan(monkeypatch):
    monkeypatch.setattr(FailGuard, "_selection_criterion", lambda self, net, valid, record: float("nan"))
    det = FailGuard(seed=0, **TINY)
    det.fit([r for r in synthetic_rollouts(seed=0, n=6, steps=20) if r.success])
    assert det.net is not None and len(det.history) >= 1
    assert np.all(np.isfinite(det.score(synthetic_rollouts(seed=1, n=1, steps=20)[0])))


def _progressing(rng, T=40, delay=0):
    """[h, a] moving along a half circle in T steps (two noise dimensions beside); with `delay`, the
    same path started `delay` steps late: every state is one the successes pass, at the wrong time."""
    from fgbench.data import Rollout

    t = np.clip(np.arange(T) - delay, 0, None)
    f = np.c_[np.cos(np.pi * t / T), np.sin(np.pi * t / T), rng.normal(0, 1, (T, 2))] + rng.normal(0, 0.05, (T, 4))
    return Rollout(features=f.astype(np.float32), success=delay == 0, action_dim=1)


def test_the_phase_input_tells_a_state_passed_early_from_the_same_state_late():
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(0)
    train = [_progressing(rng) for _ in range(12)]
    test = [_progressing(rng) for _ in range(10)] + [_progressing(rng, delay=20) for _ in range(10)]
    auroc = {}
    for phase in (0.0, 1.0):
        det = FailGuardPlus(seed=0, **{**TINY, "steps": 150, "eval_every": 50, "batch_size": 16}, phase=phase,
                            distance_weight=0.0)  # the net's use of the phase alone
        det.fit(train)
        auroc[phase] = roc_auc_score([r.success is False for r in test], [det.score(r).max() for r in test])
    assert auroc[1.0] > 0.9 and auroc[1.0] > auroc[0.0] + 0.2, auroc
    # the phase column: t / H standardised to spread `phase`, the same streamed as in batch
    det = FailGuardPlus(seed=0, **TINY, phase=2.0)
    det.fit(train)
    column = det.inputs.rollout(test[0])[:, -1]
    np.testing.assert_allclose(column, 2.0 * (np.arange(40) / 40 - 0.5) * np.sqrt(12), rtol=1e-6)
    from fgbench.data import Frame

    assert det.inputs.frame(Frame(t=7, features=test[0].features[7])) == pytest.approx(det.inputs.rollout(test[0])[7])
    with pytest.raises(FgbenchError, match="phase must be >= 0"):
        FailGuardPlus(phase=-1.0)
