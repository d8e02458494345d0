"""Restart protocol: attempt bookkeeping on a fake env/policy/monitor (no MuJoCo), then one small real run."""

import dataclasses
import json
import math

import numpy as np
import pandas as pd
import pytest

from fgbench.protocols.restart import (MAX_RESTARTS, RESTART_SEED_STRIDE, AttemptPlan, draw_disturbance,
                                       pick_episode, plan_attempts, plot_restart_episode, run_attempt, run_episode,
                                       summarise)
from fgbench.detector import Detector
from fgbench.taskspec import DisturbanceSpec

PUSH = DisturbanceSpec(name="push", kind="displace", start=2, joint="obj", offset=(0.0, 0.05, 0.0))
NOISE = DisturbanceSpec(name="noise", kind="action_noise", start=1, dims=(0, 2), sigma=0.5, duration=3)
HORIZON = 20


class FakeEnv:
    """Succeeds at step success_at(seed, displaced) (None = never); logs resets, displacements, actions."""

    def __init__(self, success_at):
        self.success_at = success_at
        self.resets, self.displaced_at, self.actions = [], [], []

    def _obs(self):
        return {"state": np.array([self.seed, self.t], dtype=float), "cam_image": np.zeros((2, 2, 3))}

    def reset(self, seed):
        self.seed, self.t, self.displaced = seed, 0, False
        self.resets.append(seed)
        self.actions.append([])
        return self._obs()

    def step(self, action):
        self.actions[-1].append(np.array(action))
        at = self.success_at(self.seed, self.displaced)
        success = at is not None and self.t == at
        self.t += 1
        return self._obs(), 0.0, success

    def displace(self, disturbance):
        self.displaced = True
        self.displaced_at.append((self.seed, self.t, disturbance.name))
        return self._obs()

    def frame(self):
        return None


class FakePolicy:
    last_chunk = None  # one action per step

    def reset(self):
        pass

    def act(self, obs):
        return np.zeros(3), obs["state"].copy()  # h = (seed, t): the monitor can read both


class FakeMonitor:
    """Score = score_fn(seed, t), read back from the frame's features [h, a]."""

    def __init__(self, score_fn):
        self.score_fn, self.resets, self.frames = score_fn, 0, []

    def reset(self):
        self.resets += 1

    def step(self, frame):
        assert "cam_image" not in frame.obs and "state" in frame.obs  # obs without images, as in rollouts
        self.frames.append(frame)
        return float(self.score_fn(int(frame.features[0]), int(frame.features[1])))


def episode(success_at, score_fn, seed=5, setting="paper", p=0.0, disturbances=(PUSH, NOISE), tau=0.5, **kw):
    env, mon = FakeEnv(success_at), FakeMonitor(score_fn)
    ep = run_episode(env, FakePolicy(), mon, seed, list(disturbances), tau, HORIZON, setting=setting, p=p, **kw)
    return ep, env, mon


def restart_seed(seed, k):
    return seed + k * RESTART_SEED_STRIDE


def test_threshold_never_exceeded_means_one_attempt():
    ep, env, _ = episode(lambda s, d: 7, lambda s, t: 0.0)
    assert ep["n_attempts"] == 1 and ep["success"] and ep["no_monitor_success"] and ep["stops"] == 0
    assert ep["attempts"][0]["first_success_step"] == 7 and ep["attempts"][0]["steps"] == 8  # stops at success
    assert env.resets == [5]
    # a timed-out attempt without an alarm ends the episode: nothing triggers a restart
    ep, env, _ = episode(lambda s, d: None, lambda s, t: 0.0)
    assert ep["n_attempts"] == 1 and not ep["success"] and not ep["no_monitor_success"]
    assert ep["attempts"][0]["steps"] == HORIZON and env.resets == [5]


def test_at_most_two_restarts_and_an_episode_fails_only_if_every_attempt_fails():
    ep, env, mon = episode(lambda s, d: None, lambda s, t: 1.0 if t >= 3 else 0.0)
    assert MAX_RESTARTS == 2
    assert ep["n_attempts"] == 3 and ep["stops"] == 3 and not ep["success"]
    assert [a["stop_step"] for a in ep["attempts"]] == [3, 3, 3]
    assert [a["env_seed"] for a in ep["attempts"]] == [5, restart_seed(5, 1), restart_seed(5, 2)]
    assert len(set(a["env_seed"] for a in ep["attempts"])) == 3  # each restart is a fresh reset
    assert ep["false_stops"] == 0 and ep["replay_mismatches"] == 0
    # a stopped attempt never executes the action that raised the alarm
    assert all(a["steps"] == 3 and len(a["scores"]) == 4 for a in ep["attempts"])
    # with max_restarts=0 the monitor can only stop
    ep, _, _ = episode(lambda s, d: None, lambda s, t: 1.0, max_restarts=0)
    assert ep["n_attempts"] == 1 and ep["stops"] == 1


def test_a_restart_that_succeeds_makes_the_episode_a_success():
    fails_first = lambda s, d: None if s == 5 else 6  # noqa: E731  the episode seed fails, restarts succeed
    alarm_first = lambda s, t: 1.0 if s == 5 and t >= 4 else 0.0  # noqa: E731
    ep, env, _ = episode(fails_first, alarm_first)
    assert ep["success"] and not ep["no_monitor_success"] and ep["n_attempts"] == 2
    assert ep["stops"] == 1 and ep["false_stops"] == 0
    a0, a1 = ep["attempts"]
    assert a0["stopped"] and not a0["success"] and a0["continuation_success"] is False
    assert a1["success"] and not a1["stopped"] and a1["first_success_step"] == 6
    # attempt 0, its unstopped re-run (for the false-stop check), then the restart
    assert env.resets == [5, 5, restart_seed(5, 1)]


def test_false_stops_are_stopped_attempts_whose_unstopped_rerun_succeeds():
    # the first attempt would succeed at step 10 but is stopped at 4; the restart succeeds
    ep, _, _ = episode(lambda s, d: 10, lambda s, t: 1.0 if s == 5 and t == 4 else 0.0)
    assert ep["success"] and ep["no_monitor_success"] and ep["n_attempts"] == 2
    a0 = ep["attempts"][0]
    assert a0["stopped"] and a0["continuation_success"] and a0["continuation_first_success_step"] == 10
    assert ep["false_stops"] == 1 and ep["replay_mismatches"] == 0
    # an alarm at the very step success would come stops first (the action is not executed): a false stop
    ep, _, _ = episode(lambda s, d: 5, lambda s, t: 1.0 if s == 5 and t == 5 else 0.0)
    assert ep["attempts"][0]["stopped"] and ep["attempts"][0]["steps"] == 5 and ep["false_stops"] == 1
    # success before the alarm: not stopped at all
    ep, _, _ = episode(lambda s, d: 3, lambda s, t: 1.0 if t >= 5 else 0.0)
    assert ep["n_attempts"] == 1 and ep["success"] and ep["stops"] == 0


def test_paper_and_strict_disturbance_recurrence():
    always_alarm = lambda s, t: 1.0 if t >= 4 else 0.0  # noqa: E731  forces three attempts
    paper, env_p, _ = episode(lambda s, d: None, always_alarm, setting="paper", p=1.0)
    strict, env_s, _ = episode(lambda s, d: None, always_alarm, setting="strict", p=1.0)
    assert paper["attempts"][0]["disturbance"] and [a["disturbance"] for a in paper["attempts"][1:]] == ["", ""]
    assert all(a["disturbance"] for a in strict["attempts"])
    assert paper["attempts"][0]["disturbance"] == strict["attempts"][0]["disturbance"]  # same first draw
    assert paper["disturbance"] == paper["attempts"][0]["disturbance"]
    none, _, _ = episode(lambda s, d: None, always_alarm, setting="strict", p=0.0)
    assert not any(a["disturbance"] for a in none["attempts"])
    # plans: the same in both settings for the first attempt; seeds derived from episode seed and index
    for seed in range(50):
        pp, ss = plan_attempts(seed, [PUSH, NOISE], 0.3, "paper"), plan_attempts(seed, [PUSH, NOISE], 0.3, "strict")
        assert pp[0] == ss[0] and all(p.disturbance is None for p in pp[1:])
        assert [p.env_seed for p in pp] == [p.env_seed for p in ss] == [restart_seed(seed, k) for k in range(3)]


def test_shared_memo_runs_the_common_first_attempt_once():
    env, mon, memo = FakeEnv(lambda s, d: 8), FakeMonitor(lambda s, t: 0.0), {}
    for setting in ("paper", "strict"):
        run_episode(env, FakePolicy(), mon, 3, [PUSH], 0.5, HORIZON, setting=setting, p=1.0, memo=memo)
    assert env.resets == [3]


def test_disturbance_draws_are_seeded_and_have_the_right_rate():
    draws = [draw_disturbance(s, 0, 0.3, [PUSH, NOISE]) for s in range(3000)]
    assert draws == [draw_disturbance(s, 0, 0.3, [PUSH, NOISE]) for s in range(3000)]  # same seed, same draw
    rate = np.mean([d is not None for d in draws])
    assert 0.27 < rate < 0.33
    assert {d.name for d in draws if d} == {"push", "noise"}
    assert draw_disturbance(1, 0, 0.3, []) is None
    assert [draw_disturbance(s, 1, 0.3, [PUSH, NOISE]) for s in range(200)] != draws[:200]  # attempts draw apart


def test_disturbances_are_applied_at_their_recorded_step():
    env, mon = FakeEnv(lambda s, d: None), FakeMonitor(lambda s, t: 0.0)
    res = run_attempt(env, FakePolicy(), mon, AttemptPlan(0, 11, PUSH), HORIZON, 0.5)
    assert res.disturbance == "push" and res.onset == PUSH.start
    assert env.displaced_at == [(11, PUSH.start, "push")]
    # action noise: exactly on its dims during [start, start + duration), the same for the same seed
    runs = []
    for _ in range(2):
        env = FakeEnv(lambda s, d: None)
        res = run_attempt(env, FakePolicy(), None, AttemptPlan(0, 11, NOISE), HORIZON, 0.5)
        runs.append(np.array(env.actions[0]))
    a = runs[0]
    noisy_steps = np.flatnonzero(np.abs(a).sum(1) > 0)
    assert list(noisy_steps) == list(range(NOISE.start, NOISE.start + NOISE.duration))
    assert np.all(a[:, 1] == 0) and np.all(np.abs(a) <= 1.0)  # dim 1 untouched, clipped to the action range
    np.testing.assert_array_equal(runs[0], runs[1])
    assert res.onset == NOISE.start and res.scores == []  # no monitor: nothing scored


def test_disturbed_episode_draw_is_recorded_and_reproducible():
    eps = [episode(lambda s, d: None if d else 9, lambda s, t: 0.0, seed=s, p=0.5)[0] for s in range(30)]
    again = [episode(lambda s, d: None if d else 9, lambda s, t: 0.0, seed=s, p=0.5)[0] for s in range(30)]
    assert [e["disturbance"] for e in eps] == [e["disturbance"] for e in again]
    for e in eps:
        if e["disturbance"] == "push":
            assert e["onset"] == PUSH.start and not e["success"]  # the fake fails when displaced
        elif e["disturbance"] == "noise":
            assert e["onset"] == NOISE.start
        else:
            assert e["onset"] == -1 and e["success"]


def test_summary_rates():
    eps = [
        {"success": True, "no_monitor_success": False, "n_attempts": 2, "stops": 1, "false_stops": 0,
         "replay_mismatches": 0, "disturbance": "push"},
        {"success": True, "no_monitor_success": True, "n_attempts": 2, "stops": 1, "false_stops": 1,
         "replay_mismatches": 0, "disturbance": ""},
        {"success": False, "no_monitor_success": False, "n_attempts": 1, "stops": 0, "false_stops": 0,
         "replay_mismatches": 0, "disturbance": ""},
        {"success": True, "no_monitor_success": True, "n_attempts": 1, "stops": 0, "false_stops": 0,
         "replay_mismatches": 0, "disturbance": ""},
    ]
    s = summarise(eps)
    a = s["all"]
    assert a["success_rate_with_monitor"].value == 0.75 and a["success_rate_no_monitor"].value == 0.5
    assert a["improvement"].value == pytest.approx(0.25) and a["mean_attempts"].value == 1.5
    assert a["stop_rate"].value == 0.5 and a["false_stops"].value == 1 and a["false_stop_rate"].value == 0.5
    assert s["disturbed"]["episodes"].value == 1 and s["disturbed"]["improvement"].value == 1.0
    assert s["undisturbed"]["false_stop_rate"].value == 1.0
    none = summarise(eps[2:])["all"]["false_stop_rate"]
    assert np.isnan(none.value) and none.reason == "no stops"
    # rows: a monitor whose tau is undefined never fires, and its rows say so
    from fgbench.metrics import Value
    from fgbench.protocols.restart import restart_rows

    undefined = Value(float("nan"), "no calibration successes")
    rows = restart_rows([{**e, "seconds": 1.0} for e in eps], {"task": "x"}, undefined, 4.0)
    by = {(r["pool"], r["metric"]): r for r in rows}
    assert "never fires" in by[("all", "improvement")]["reason"] and by[("all", "episodes")]["reason"] == ""
    assert by[("all", "episode_seconds")]["value"] == 4.0 and by[("all", "wall_seconds")]["value"] == 4.0


def test_restart_figure_is_drawn_from_an_episode_record(tmp_path):
    ep, _, _ = episode(lambda s, d: None if s == 5 else 6, lambda s, t: 1.0 if s == 5 and t >= 4 else 0.2,
                       p=1.0)
    assert pick_episode([{"stops": 0, "success": True}, ep]) is ep
    path = plot_restart_episode(json.loads(json.dumps(ep)), 0.5, tmp_path / "fig" / "restart.png")
    assert path.stat().st_size > 1000


@pytest.mark.slow
class _FitRaises(Detector):
    """A method author's detector whose fit is broken: its rows say `error`, the others' are written."""

    def fit(self, train):
        raise RuntimeError("my fit is broken")

    def reset(self):
        pass

    def step(self, frame):
        return 0.0


def test_restart_and_timing_smoke_runs_end_to_end(tmp_path, monkeypatch):
    """`fgbench restart` and `fgbench timing` on the real Lift task, smoke profile, Mahalanobis (and a
    detector whose fit raises), from an empty cache."""
    from typer.testing import CliRunner

    from fgbench.cli import app
    from fgbench.detector import DETECTORS

    DETECTORS.names()
    monkeypatch.setitem(DETECTORS._items, "fit_raises", _FitRaises)
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results"))
    # smoke calibrates on 8 rollouts: alpha 0.25 gives a finite tau (0.05 would need 19 successes)
    args = ["restart", "--task", "lift", "--profile", "smoke", "--detector", "fit_raises", "--detector", "mahalanobis",
            "--episodes", "4", "--alpha", "0.25", "--p-disturb", "0.5", "--setting", "paper", "--setting", "strict",
            "--workers", "1"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    assert result.exit_code == 1, result.output  # the broken detector, said at the end
    assert "error restart lift/low_dim fit_raises seed 0: RuntimeError: my fit is broken" in result.output
    df = pd.read_csv(tmp_path / "results" / "smoke" / "restart.csv")
    broken = df[df.detector == "fit_raises"]
    assert set(broken.metric) == {"error"} and set(broken.setting) == {"paper", "strict"}
    df = df[df.detector == "mahalanobis"]
    assert set(df.setting) == {"paper", "strict"}
    allp = df[df["pool"] == "all"].set_index(["setting", "metric"]).value
    for s in ("paper", "strict"):
        assert allp[(s, "episodes")] == 4
        assert 1 <= allp[(s, "mean_attempts")] <= 3
        assert allp[(s, "improvement")] == pytest.approx(allp[(s, "success_rate_with_monitor")]
                                                         - allp[(s, "success_rate_no_monitor")])
        assert allp[(s, "replay_mismatches")] == 0  # the unstopped re-runs replay the stopped attempts exactly
    # the same episode seeds without a monitor: identical in both settings
    assert allp[("paper", "success_rate_no_monitor")] == allp[("strict", "success_rate_no_monitor")]
    if not np.isfinite(allp[("paper", "threshold")]):  # the smoke policy may give no calibration success
        assert allp[("paper", "stops")] == 0 and allp[("paper", "improvement")] == 0
    assert {"git_commit", "torch", "p_disturb", "alpha", "detail"} <= set(df.columns)
    assert (tmp_path / "results" / "smoke" / "figures" / "restart_lift_low_dim_mahalanobis.png").exists()
    detail = json.loads(open(df.detail.iloc[0]).read())
    assert len(detail["episodes"]) == 4 and all(e["attempts"][0]["scores"] for e in detail["episodes"])
    # a second run reuses the cached episodes
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 1 and "restart mahalanobis seed 0" not in again.output

    # stops on the real env, in this process (the worker function itself); MuJoCo re-runs of a
    # stopped attempt replay it exactly, so false stops are measured on the same run. tau comes from
    # the episode's own unmonitored first attempt (the same seed replays it), below its peak so the
    # monitor must fire: a tau from the smoke policy's few calibration successes may never be reached
    # in 40 steps (it was not, with one success).
    from fgbench.protocols.restart import RestartJob, restart_job

    det_path = next((tmp_path / "cache" / "detectors").glob("lift-low_dim-mahalanobis-s0-*.pkl"))
    policy = next((tmp_path / "cache" / "policies").glob("lift-low_dim-*.pt"))
    job = RestartJob(str(policy), str(det_path), "lift", "low_dim", 40_001, ("paper", "strict"), math.inf, 40, p=1.0)
    unmonitored, _ = restart_job(job)
    assert unmonitored["stops"] == 0 and unmonitored["n_attempts"] == 1
    scores = np.asarray(unmonitored["attempts"][0]["scores"], dtype=float)
    assert scores.max() > np.median(scores)  # a score that varies over the attempt
    tau = float(np.median(scores) + scores.max()) / 2
    paper, strict = restart_job(dataclasses.replace(job, tau=tau))
    assert paper["attempts"][0]["scores"] == unmonitored["attempts"][0]["scores"][:len(paper["attempts"][0]["scores"])]
    for ep in (paper, strict):
        assert ep["stops"] >= 1 and ep["replay_mismatches"] == 0
        assert all(a["stopped"] for a in ep["attempts"][:-1])  # only an alarm restarts
        assert not ep["attempts"][-1]["stopped"] or ep["n_attempts"] == 3
    assert paper["attempts"][0] == strict["attempts"][0]  # the shared first attempt
    assert paper["disturbance"] and all(a["disturbance"] == "" for a in paper["attempts"][1:])

    # the timing protocol on the same cache (the fitted detector is shared): rows and figure
    result = CliRunner().invoke(app, ["timing", "--task", "lift", "--profile", "smoke", "-d", "fit_raises", "-d",
                                      "mahalanobis", "--alpha", "0.25", "--n", "2", "--workers", "1"],
                                env={"COLUMNS": "200"})
    assert result.exit_code == 1, result.output
    assert "error timing lift/low_dim fit_raises seed 0: RuntimeError: my fit is broken" in result.output
    tm = pd.read_csv(tmp_path / "results" / "smoke" / "timing.csv")
    assert set(tm[tm.detector == "fit_raises"].metric) == {"error"}
    tm = tm[tm.detector == "mahalanobis"]
    assert set(tm.case) == {"shift", "slip"} and {"detected_fraction", "returns_below_tau_within_n"} <= set(tm.metric)
    onset = tm[(tm.metric == "onset_step") & (tm.case == "shift")].value.iloc[0]
    assert onset == 25  # lift's displace_object step
    figure = tmp_path / "results" / "smoke" / "figures" / "timing_lift_low_dim.png"
    assert figure.exists()  # the first figure of a cell is drawn even from a subset of the profile's detectors
    drawn = figure.stat().st_mtime_ns
    again = CliRunner().invoke(app, ["timing", "--task", "lift", "--profile", "smoke", "-d", "mahalanobis",
                                     "--alpha", "0.25", "--n", "2", "--workers", "1"], env={"COLUMNS": "200"})
    assert again.exit_code == 0, again.output
    assert "left as it was" in again.output and figure.stat().st_mtime_ns == drawn  # a drawn one never loses detectors
