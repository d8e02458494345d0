import math

import numpy as np
import pytest

from fgbench import metrics as M


def test_auroc_auprc_hand_computed_with_a_tie():
    labels = [1, 1, 0, 0, 0]
    scores = [0.9, 0.5, 0.5, 0.2, 0.1]
    # pairs (pos, neg): 0.9 beats all 3; 0.5 ties one (1/2) and beats two -> (3 + 2.5) / 6
    assert M.auroc(labels, scores).value == pytest.approx(5.5 / 6)
    # average precision: thresholds 0.9 -> P=1,R=.5 ; 0.5 -> P=2/3,R=1 -> AP = .5*1 + .5*2/3
    assert M.auprc(labels, scores).value == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert M.prevalence(labels) == pytest.approx(0.4)


def test_one_class_sets_are_undefined_with_a_reason():
    v = M.auroc([0, 0, 0], [0.1, 0.2, 0.3])
    assert math.isnan(v.value) and v.reason == "no failures in this set"
    v = M.auprc([1, 1], [0.1, 0.2])
    assert math.isnan(v.value) and v.reason == "no successes in this set"
    assert math.isnan(M.tpr_at_fpr([1], [0.3], 0.05).value)


def test_tpr_at_fpr():
    labels = [0] * 20 + [1] * 4
    scores = list(np.arange(20) / 100) + [0.5, 0.185, 0.05, 0.01]
    # FPR <= 5 % allows one false positive (1/20): threshold at 0.18 catches 0.5 and 0.185
    assert M.tpr_at_fpr(labels, scores, 0.05).value == pytest.approx(0.5)
    assert M.tpr_at_fpr(labels, scores, 0.0).value == pytest.approx(0.25)  # only 0.5 beats every negative (max 0.19)


def test_conformal_threshold_quantile_and_too_few():
    s = np.arange(1, 20)  # n = 19, alpha 0.1: k = ceil(20 * 0.9) = 18
    assert M.conformal_threshold(s, 0.1).value == 18
    v = M.conformal_threshold([1, 2, 3], 0.05)
    assert v.value == math.inf and "too few" in v.reason and "need 19" in v.reason
    for alpha in (0.05, 0.1, 0.2, 0.01):  # the least count is the first with a finite threshold
        n = M.min_calibration_successes(alpha)
        assert math.isfinite(M.conformal_threshold(np.arange(n), alpha).value)
        assert M.conformal_threshold(np.arange(n - 1), alpha).value == math.inf


def test_conformal_threshold_controls_false_alarms_on_fresh_successes():
    rng = np.random.default_rng(0)
    alpha, fprs = 0.05, []
    for _ in range(200):
        calib = rng.gamma(2.0, size=99)
        tau = M.conformal_threshold(calib, alpha).value
        fresh = rng.gamma(2.0, size=2000)
        fprs.append((fresh > tau).mean())
    # marginal guarantee E[FPR] <= alpha; 200 repetitions: standard error ~ 0.0015
    assert np.mean(fprs) <= alpha + 0.005
    assert np.mean(fprs) >= alpha - 0.02  # and not vacuously conservative


def test_thresholded_metrics_and_detection_times():
    labels = [1, 1, 0, 0]
    traj = [np.array([0, 0, 5, 6]), np.array([0, 0, 0, 0]), np.array([0, 7, 0, 0]), np.array([0, 0, 0, 0])]
    scores = M.trajectory_scores(traj)
    out = M.thresholded(labels, scores, 1.0)
    assert out["tpr"].value == 0.5 and out["fpr"].value == 0.5
    assert out["balanced_accuracy"].value == 0.5 and out["f1"].value == pytest.approx(0.5)
    times = M.detection_times(traj, labels, 1.0)
    assert times["detection_step"].value == 2 and times["detection_fraction"].value == 0.5
    assert times["false_alarm_step"].value == 1
    none = M.detection_times(traj, [0, 0, 0, 0], 100.0)
    assert math.isnan(none["detection_step"].value) and none["detection_step"].reason == "no true positives"


def test_prefix_scores_use_only_the_first_steps():
    traj = [np.array([0.1, 0.2, 0.9]), np.array([0.3, 0.1])]
    np.testing.assert_array_equal(M.trajectory_scores(traj, upto=2), [0.2, 0.3])
    np.testing.assert_array_equal(M.trajectory_scores(traj), [0.9, 0.3])


def test_warmup_diagnostics_leave_out_the_first_steps():
    # successes peak at the start (a partial-window artefact), failures later
    ok = [np.r_[0.9, np.full(9, 0.1)], np.r_[0.8, np.full(9, 0.2)]]
    fail = [np.r_[0.1, 0.1, 0.1, np.full(7, 0.5)], np.r_[0.2, 0.2, 0.2, np.full(7, 0.6)]]
    labels = [0, 0, 1, 1]
    assert M.auroc(labels, M.trajectory_scores(ok + fail)).value == 0.0  # the start decides the max
    assert M.auroc(labels, M.trajectory_scores(ok + fail, start=3)).value == 1.0
    np.testing.assert_array_equal(M.trajectory_scores(ok, start=1, upto=3), [0.1, 0.2])
    assert M.max_in_first_steps(ok + fail, 3).value == 0.5
    assert math.isnan(M.max_in_first_steps([], 3).value)


def test_the_conformal_band_bounds_fresh_successes_at_alpha_and_catches_late_drifts():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 50)

    def successes(n):  # a score that rises over the episode, with noise: one threshold fits it badly
        return [3 * t + rng.normal(0, 0.1, 50) for _ in range(n)]

    fresh = successes(1000)
    # the guarantee holds on average over calibration draws (one draw's rate has a std of ~0.025)
    crossed = [np.mean([a is not None for a in M.band_alarms(fresh, M.conformal_band(successes(200), 0.1, rng))])
               for _ in range(10)]
    assert np.mean(crossed) <= 0.1 + 0.02
    band = M.conformal_band(successes(200), 0.1, np.random.default_rng(1))
    early_failures = [3 * t + rng.normal(0, 0.1, 50) + np.where(t < 0.3, 1.0, 0.0) for _ in range(50)]
    tau = M.conformal_threshold(M.trajectory_scores(successes(200)), 0.1).value
    band_tpr = M.band_metrics(early_failures, np.ones(50), band)["band_tpr"].value
    threshold_tpr = np.mean(M.trajectory_scores(early_failures) > tau)
    assert band_tpr > 0.9 and threshold_tpr < 0.3  # an early bump only a per-step threshold sees
    m = M.band_metrics(early_failures + fresh[:50], np.r_[np.ones(50), np.zeros(50)], band)
    assert m["band_detection_fraction"].value < 0.3 and 0.8 < m["band_tnr"].value <= 1


def test_a_band_from_too_few_successes_is_infinite_with_a_reason():
    band = M.conformal_band([np.zeros(10)] * 5, 0.05, np.random.default_rng(0))
    assert band.width == float("inf") and "too few for a band at alpha=0.05" in band.reason
    m = M.band_metrics([np.ones(10)], [1], band)
    assert np.isnan(m["band_tpr"].value) and m["band_tpr"].reason == band.reason
