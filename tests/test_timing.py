"""Timing protocol: detection delay and recovery on synthetic score curves, the figure, the case rows."""

import numpy as np
import pytest

from fgbench.protocols.timing import (_robust_ylim, band, case_rows, delay_summary, detection_delays, first_alarm,
                                      plot_timing, pre_onset_alarms, recovery_fraction, settle_delays)

TAU = 1.0


def curve(T=60, above=()):
    """Scores 0 everywhere except 2.0 (> tau) on the given [start, stop) ranges."""
    s = np.zeros(T)
    for a, b in above:
        s[a:b] = 2.0
    return s


def test_first_alarm_and_detection_delay():
    onset = 20
    curves = [
        curve(above=[(23, 40)]),  # detected 3 steps after the onset
        curve(above=[(20, 21)]),  # at the onset step itself: delay 0
        curve(above=[(5, 8)]),  # only before the onset: a false alarm, not a detection
        curve(above=[(5, 8), (30, 31)]),  # false alarm first, then detected at 30
        curve(),  # never
    ]
    d = detection_delays(curves, onset, TAU)
    np.testing.assert_array_equal(d[:2], [3, 0])
    assert np.isnan(d[2]) and d[3] == 10 and np.isnan(d[4])
    np.testing.assert_array_equal(pre_onset_alarms(curves, onset, TAU), [False, False, True, True, False])
    assert first_alarm(curves[0], TAU) == 23 and first_alarm(curves[4], TAU) is None
    # the score must exceed tau: equal is no alarm
    assert np.isnan(detection_delays([np.full(30, TAU)], 10, TAU)[0])
    # per-rollout onsets
    np.testing.assert_array_equal(detection_delays([curve(above=[(12, 13)])] * 2, [10, 12], TAU), [2, 0])
    s = delay_summary(d)
    assert s["rollouts"].value == 5 and s["detected_fraction"].value == pytest.approx(3 / 5)
    assert s["median_delay_steps"].value == 3 and s["mean_delay_steps"].value == pytest.approx(13 / 3)
    none = delay_summary(np.array([np.nan, np.nan]))
    assert none["detected_fraction"].value == 0 and np.isnan(none["median_delay_steps"].value)
    assert none["median_delay_steps"].reason


def test_settle_delay_and_recovery_fraction():
    end, within = 30, 10
    curves = [
        curve(above=[(20, 30)]),  # alarm only during the slip: settled at once (0)
        curve(above=[(20, 36)]),  # back below 6 steps after the end: recovered within 10
        curve(above=[(20, 36), (50, 52)]),  # dips, then alarms again at 50-51: settles at 52, 22 steps late
        curve(above=[(25, 60)]),  # never comes back
        curve(),  # never alarmed
    ]
    np.testing.assert_array_equal(settle_delays(curves, end, TAU), [0, 6, 22, 30, 0])
    assert recovery_fraction(curves, end, TAU, within).value == pytest.approx(3 / 5)
    assert recovery_fraction(curves, end, TAU, 30).value == 1.0
    short = recovery_fraction([curve(T=20)], end, TAU, within)
    assert np.isnan(short.value) and short.reason


def test_case_rows_pools():
    success = np.array([True, True, False, False])
    scores = [curve(above=[(20, 30)]), curve(), curve(above=[(22, 60)]), curve(above=[(5, 6)])]
    onsets = np.full(4, 15)
    rows = {(r["pool"], r["metric"]): r["value"] for r in
            case_rows("slip", scores, success, onsets, TAU, onsets + 10, within=5)}
    assert rows[("all", "onset_step")] == 15
    assert rows[("recovered", "rollouts")] == 2 and rows[("failed", "rollouts")] == 2
    assert rows[("recovered", "detected_fraction")] == 0.5 and rows[("recovered", "median_delay_steps")] == 5
    assert rows[("recovered", "returns_below_tau_within_n")] == 1.0
    assert rows[("failed", "returns_below_tau_within_n")] == 0.5 and rows[("failed", "pre_onset_alarm_fraction")] == 0.5
    undefined = case_rows("slip", scores, success, onsets, float("nan"), onsets + 10, 5, "no calibration successes")
    for r in undefined:  # no threshold: nothing is "detected" or "recovered"; every such number says why
        if r["metric"] in ("rollouts", "onset_step"):
            assert np.isfinite(r["value"])
        else:
            assert np.isnan(r["value"]) and "no calibration successes" in r["reason"]
    shift = {(r["pool"], r["metric"]) for r in case_rows("shift", scores, success, onsets, TAU, None, within=5)}
    assert ("succeeded", "detected_fraction") in shift and not any(m == "returns_below_tau_within_n" for _, m in shift)


def test_band_and_figure(tmp_path):
    b = band([np.array([0.0, 1.0, 2.0]), np.array([2.0, 3.0])])
    np.testing.assert_allclose(b["mean"], [1.0, 2.0, 2.0])
    np.testing.assert_allclose(b["median"], [1.0, 2.0, 2.0])
    rng = np.random.default_rng(0)
    scores = [np.r_[rng.random(25), 5 + rng.random(35)] for _ in range(6)]
    success = np.array([True, False] * 3)
    panels = {
        "det_a": {"shift": {"scores": scores, "success": success, "onset": 25, "end": None, "tau": 1.0},
                  "slip": {"scores": scores, "success": success, "onset": 10, "end": 20, "tau": 1.0}},
        "det_b": {"shift": {"scores": [s * 1e4 + 1 for s in scores], "success": success, "onset": 25, "end": None,
                            "tau": float("inf")}},
    }
    path = plot_timing(panels, tmp_path / "figures" / "timing_x.png", title="t")
    assert path.exists() and path.stat().st_size > 1000


def test_timing_y_range_follows_the_bands_not_a_runaway_mean():
    from matplotlib.figure import Figure

    ax = Figure().add_subplot()
    # q25/q75 curves and tau near 1; one rollout at 1e5 drives the mean, which is not passed in
    _robust_ylim(ax, np.array([0.5, 1.0, 2.0]), log_scale=False)
    lo, hi = ax.get_ylim()
    assert lo < 0.5 and 2.0 < hi < 3.0
    ax.set_yscale("log")
    _robust_ylim(ax, np.array([-1.0, 1.0, 100.0]), log_scale=True)  # non-positive values cannot be drawn on log
    np.testing.assert_allclose(ax.get_ylim(), (1 / 3, 300))
