"""The timing protocol (the paper's Sec. 5.2.4 and Figure 3): how fast a detector reacts to an OoD
shift injected at a known step, and whether its score comes back down after a transient slip.

    shift   the task's `displace_object` disturbance (configurable): an object jumps at a fixed step
            (the onset). Detection delay of a rollout = first step t >= onset with score > tau, minus
            the onset (0 = the step of the jump); undetected rollouts have no delay (NaN) and count
            against `detected_fraction`. Alarms before the onset are reported apart
            (`pre_onset_alarm_fraction`): they are false alarms, not fast detections.
    slip    the task's `action_noise` disturbance (configurable): noise on the executed action during
            [start, start + duration), which the policy often recovers from. For the rollouts that
            still succeed ("recovered"), settle delay = steps after the noise ends until the score is
            <= tau for the rest of the rollout (0 if it never exceeds tau after the noise ends);
            `returns_below_tau_within_n` = the fraction of recovered rollouts with settle delay <= N
            (`recover_within` column). A monitor that stays above tau after a recovered slip would
            stop a run that was going to succeed.

tau is the one every protocol uses (`common.calibrated_detector`: the same cached fit as the
detection protocol's). The rollouts are the detection protocol's test rollouts of those conditions
(`common.collection_config`, so the cache is shared), scored offline with `detector.score(rollout)`,
which equals streaming by the Detector contract.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from fgbench import metrics as M
from fgbench.cache import atomic_path
from fgbench.data import IN_DOMAIN
from fgbench.errors import FgbenchError, one_line
from fgbench.profile import Profile
from fgbench.protocols.base import Job, Protocol, register_protocol
from fgbench.protocols.common import (ERROR_METRIC, calibrated_detector, checked_scores, collect_condition,
                                      collect_sets, collection_config, fit_inputs, not_run_reason)
from fgbench.tables import and_over_policies, metric_table
from fgbench.taskspec import get_task

RESULT_KEY = ["task", "modality", "policy_seed", "detector", "seed", "case", "pool", "metric"]
RECOVER_WITHIN = 20  # steps after a slip ends within which the score should settle below tau
SHIFT, SLIP = "displace_object", "action_noise"


# -- per-rollout measures -------------------------------------------------------------------------
def first_alarm(scores: np.ndarray, tau: float, start: int = 0) -> int | None:
    """First step t >= start with scores[t] > tau, or None."""
    hits = np.flatnonzero(np.asarray(scores, dtype=float)[start:] > tau)
    return int(hits[0]) + start if len(hits) else None


def detection_delays(step_scores: Sequence[np.ndarray], onsets, tau: float) -> np.ndarray:
    """Per rollout: first alarm at or after its onset, minus the onset, in steps (NaN: no alarm)."""
    onsets = np.broadcast_to(np.asarray(onsets, dtype=int), (len(step_scores),))
    out = np.full(len(step_scores), np.nan)
    for i, (s, onset) in enumerate(zip(step_scores, onsets)):
        t = first_alarm(s, tau, int(onset))
        if t is not None:
            out[i] = t - onset
    return out


def pre_onset_alarms(step_scores: Sequence[np.ndarray], onsets, tau: float) -> np.ndarray:
    onsets = np.broadcast_to(np.asarray(onsets, dtype=int), (len(step_scores),))
    return np.array([bool(np.any(np.asarray(s[:o], dtype=float) > tau)) for s, o in zip(step_scores, onsets)])


def settle_delays(step_scores: Sequence[np.ndarray], ends, tau: float) -> np.ndarray:
    """Per rollout: steps after `end` until the score stays <= tau to the end of the rollout
    (0 if it never exceeds tau from `end` on; NaN if the rollout is no longer than `end`)."""
    ends = np.broadcast_to(np.asarray(ends, dtype=int), (len(step_scores),))
    out = np.full(len(step_scores), np.nan)
    for i, (s, end) in enumerate(zip(step_scores, ends)):
        s = np.asarray(s, dtype=float)
        if len(s) <= end:
            continue
        above = np.flatnonzero(s[end:] > tau)
        out[i] = 0.0 if not len(above) else float(above[-1] + 1)
    return out


def recovery_fraction(step_scores: Sequence[np.ndarray], ends, tau: float, within: int = RECOVER_WITHIN) -> M.Value:
    """Fraction of rollouts whose score is back below tau (and stays there) within `within` steps of `end`."""
    d = settle_delays(step_scores, ends, tau)
    d = d[np.isfinite(d)]
    if not len(d):
        return M.Value(float("nan"), "no rollouts longer than the disturbance")
    return M.Value(float(np.mean(d <= within)))


def delay_summary(delays: np.ndarray) -> dict[str, M.Value]:
    n = len(delays)
    hit = delays[np.isfinite(delays)]
    none = "no rollouts" if not n else "no alarm at or after the onset in any rollout"
    q = (lambda p: M.Value(float(np.quantile(hit, p)))) if len(hit) else (lambda p: M.Value(float("nan"), none))
    return {
        "rollouts": M.Value(float(n)),
        "detected_fraction": M.Value(len(hit) / n) if n else M.Value(float("nan"), none),
        "median_delay_steps": q(0.5),
        "delay_q25_steps": q(0.25),
        "delay_q75_steps": q(0.75),
        "mean_delay_steps": M.Value(float(hit.mean())) if len(hit) else M.Value(float("nan"), none),
    }


def band(step_scores: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """Per step over rollouts: mean, median, 25th and 75th percentile (unequal lengths NaN-padded)."""
    T = max(len(s) for s in step_scores)
    x = np.full((len(step_scores), T), np.nan)
    for i, s in enumerate(step_scores):
        x[i, : len(s)] = s
    q25, q50, q75 = np.nanquantile(x, [0.25, 0.5, 0.75], axis=0)
    return {"mean": np.nanmean(x, 0), "median": q50, "q25": q25, "q75": q75}


def case_rows(case: str, scores: list[np.ndarray], success: np.ndarray, onsets: np.ndarray, tau: float,
              end: np.ndarray | None, within: int, tau_reason: str = "") -> list[dict]:
    """Tidy metric rows ({pool, metric, value, reason}) of one case of one detector/seed."""
    success = np.asarray(success, dtype=bool)
    delays = detection_delays(scores, onsets, tau)
    pre = pre_onset_alarms(scores, onsets, tau)
    pools = {"all": np.ones(len(scores), bool), "failed": ~success,
             ("recovered" if case == "slip" else "succeeded"): success}
    rows = [{"pool": "all", "metric": "onset_step", "value": float(np.median(onsets)) if len(onsets) else math.nan,
             "reason": ""}]
    for pool, mask in pools.items():
        vals = delay_summary(delays[mask])
        vals["pre_onset_alarm_fraction"] = M.Value(float(pre[mask].mean())) if mask.any() else \
            M.Value(float("nan"), "no rollouts")
        if end is not None:
            sel = [s for s, m in zip(scores, mask) if m]
            vals["returns_below_tau_within_n"] = recovery_fraction(sel, end[mask], tau, within) if sel else \
                M.Value(float("nan"), "no rollouts")
            settle = settle_delays(sel, end[mask], tau) if sel else np.array([])
            settle = settle[np.isfinite(settle)]
            vals["median_settle_delay_steps"] = M.Value(float(np.median(settle))) if len(settle) else \
                M.Value(float("nan"), "no rollouts")
        rows += [{"pool": pool, "metric": k, "value": v.value, "reason": v.reason} for k, v in vals.items()]
    if not math.isfinite(tau):  # nothing can alarm: every threshold-based number is undefined, not 0 or 1
        why = f"tau is {tau}" + (f" ({tau_reason})" if tau_reason else "")
        for r in rows:
            if r["metric"] not in ("rollouts", "onset_step"):
                r["value"], r["reason"] = math.nan, why
    return rows


# -- the figure -----------------------------------------------------------------------------------
def plot_timing(panels: dict[str, dict[str, dict]], path: Path, title: str = "") -> Path:
    """panels: detector -> case -> {scores, success, onset, end (or None), tau, label}. One row per
    detector, one column per case: mean score and inter-quartile band per outcome, tau, onset (Figure 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    detectors = list(panels)
    cases = list(dict.fromkeys(c for d in panels.values() for c in d))
    # constrained layout leaves room for the suptitle (tight_layout let it overlap the top row)
    fig, axes = plt.subplots(len(detectors), len(cases), figsize=(4.6 * len(cases), 2.4 * len(detectors) + 0.6),
                             squeeze=False, layout="constrained")
    for i, det in enumerate(detectors):
        for j, case in enumerate(cases):
            ax = axes[i][j]
            p = panels[det].get(case)
            if p is None:
                ax.set_axis_off()
                continue
            success = np.asarray(p["success"], dtype=bool)
            robust = []  # the IQR bands (and tau): the y-range is fitted to them, not to the outlier-driven mean
            for mask, colour, name in ((~success, "tab:red", "failed"), (success, "tab:green", "succeeded")):
                sel = [s for s, m in zip(p["scores"], mask) if m]
                if not sel:
                    continue
                b = band(sel)
                t = np.arange(len(b["mean"]))
                ax.plot(t, b["median"], color=colour, lw=1.4, label=f"{name}: median, IQR")
                ax.fill_between(t, b["q25"], b["q75"], color=colour, alpha=0.2, lw=0)
                ax.plot(t, b["mean"], color=colour, lw=0.7, ls=":", label=f"{name}: mean")
                robust += [b["q25"], b["q75"]]
            tau = p["tau"]
            if math.isfinite(tau):
                ax.axhline(tau, color="k", ls="--", lw=1, label="tau")
                robust.append(np.array([tau]))
            ax.axvline(p["onset"], color="tab:orange", lw=1.2, label="onset")
            if p.get("end") is not None:
                ax.axvline(p["end"], color="tab:orange", ls=":", lw=1.2, label="disturbance ends")
            allv = np.concatenate([np.asarray(s, float) for s in p["scores"]]) if p["scores"] else np.array([1.0])
            log_scale = math.isfinite(tau) and tau > 0 and np.all(allv > 0) and allv.max() / tau > 50
            if log_scale:
                ax.set_yscale("log")
            _robust_ylim(ax, np.concatenate(robust) if robust else allv, log_scale)
            counts = f"{int((~success).sum())} failed, {int(success.sum())} succeeded"
            tau_text = f", tau {tau:.3g}" if math.isfinite(tau) else ""
            ax.set_title(f"{det}: {p.get('label', case)}\n{counts}{tau_text}", fontsize=8)
            if i == len(detectors) - 1:
                ax.set_xlabel("control step")
            if j == 0:
                ax.set_ylabel("failure score")
            if i == 0:  # the same entries in every panel: one legend per column
                ax.legend(fontsize=6, loc="best")
    if title:
        fig.suptitle(title, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def _robust_ylim(ax, values: np.ndarray, log_scale: bool) -> None:
    """Fit the y-range to the median/IQR curves and tau, with a margin; a few runaway rollouts (one
    at 1e5 where the rest sit near 1) would otherwise flatten every other curve to the axis."""
    v = values[np.isfinite(values)]
    if log_scale:
        v = v[v > 0]
    if not len(v):
        return
    lo, hi = float(v.min()), float(v.max())
    if log_scale:
        ax.set_ylim(lo / 3, hi * 3)
    else:
        pad = 0.1 * (hi - lo) or 0.1 * max(abs(hi), 1.0)
        ax.set_ylim(lo - pad, hi + pad)


# -- the protocol ---------------------------------------------------------------------------------
def run_timing(task: str, modality: str, detectors: list[str], profile: Profile, seeds: list[int] | None = None,
               shift: str = SHIFT, slip: str | None = SLIP, n: int | None = None, within: int = RECOVER_WITHIN,
               workers: int | None = None, log=print, policy_seed: int = 0) -> Path:
    """Score shifted and slipped rollouts of the cell's policy `policy_seed` with every detector x
    seed; upsert results/<profile>/timing.csv and draw
    results/<profile>/figures/timing_<task>_<modality>.png (first policy, first seed)."""
    from fgbench.detector import get_detector
    from fgbench.provenance import provenance
    from fgbench.results import results_dir, upsert_rows

    spec = get_task(task)
    spec.modality(modality)
    cases = {"shift": spec.disturbance(shift)}
    if slip:
        d = spec.disturbance(slip)
        if d.kind != "action_noise":
            raise FgbenchError(f"the slip case needs an action_noise disturbance; {slip!r} is {d.kind!r}")
        cases["slip"] = d
    for det in detectors:
        get_detector(det)
    seeds = list(range(profile.detector_seeds)) if seeds is None else list(seeds)
    sets = collect_sets(task, modality, profile, workers=workers, include_test=False, policy_seed=policy_seed)
    rollouts, files = {}, {}
    for case, d in cases.items():  # the detection protocol's test rollouts of these conditions
        config = collection_config(task, modality, profile, "test", IN_DOMAIN, d.name, n=n)
        rollouts[case], files[case] = collect_condition(sets.policy_path, config, workers)
    out = results_dir() / profile.results_name / "timing.csv"
    prov = provenance()
    panels: dict[str, dict] = {}
    for detector in detectors:
        config = profile.detector_config.get(detector, {})
        for seed in seeds:
            base = {"task": task, "modality": modality, "policy_seed": policy_seed, "demos_source": sets.demos_source,
                    "profile": profile.results_name,
                    "detector": detector, "seed": seed, "alpha": profile.alpha, "recover_within": within,
                    "detector_config": json.dumps(config, sort_keys=True),
                    "rollout_files": json.dumps({**fit_inputs(sets.files), **files}, sort_keys=True)}
            reason = not_run_reason(detector, profile, sets)
            if reason is not None:
                log(f"{detector}: not run ({reason})")
                upsert_rows(out, [{**base, "case": c, "disturbance": d.name, "pool": "all", "metric": "not_run",
                                   "value": float("nan"), "reason": reason, **prov} for c, d in cases.items()],
                            key=RESULT_KEY)
                break
            log(f"{task}/{modality}: timing {detector} seed {seed}")
            try:
                rows, seed_panels = _timing_rows(detector, seed, sets, profile, task, modality, cases, rollouts,
                                                 base, within)
            except Exception as exc:  # noqa: BLE001 - a detector's own failure is its row, not the run's end
                log(f"error: {detector} seed {seed}: {one_line(exc)}")
                rows, seed_panels = [{**base, "case": c, "disturbance": d.name, "pool": "all", "metric": ERROR_METRIC,
                                      "value": float("nan"), "reason": one_line(exc)} for c, d in cases.items()], {}
            if seed == seeds[0] and seed_panels:
                panels[detector] = seed_panels
            upsert_rows(out, [{**r, **prov} for r in rows], key=RESULT_KEY)
    figure = results_dir() / profile.results_name / "figures" / f"timing_{task}_{modality}.png"
    missing = [d for d in profile.detectors if d not in detectors]
    if panels and policy_seed == 0 and missing and figure.exists():  # a drawn figure never loses detectors
        log(f"figure {figure.name} left as it was: this run scored {len(detectors)} of the profile's "
            f"detectors; `fgbench timing -t {task}` without -d redraws it")
    elif panels and policy_seed == 0:
        plot_timing(panels, figure, title=f"{task}/{modality}: score around an injected OoD shift and a transient "
                                          f"slip (median with inter-quartile band, mean dotted; seed {seeds[0]})")
        log(f"figure: {figure}")
    return out


def _timing_rows(detector: str, seed: int, sets, profile: Profile, task: str, modality: str, cases: dict,
                 rollouts: dict, base: dict, within: int) -> tuple[list[dict], dict]:
    """One (detector, seed): its fitted, calibrated detector scores each case's rollouts. Returns the
    result rows and the figure panels of each case."""
    fitted = calibrated_detector(detector, seed, sets, profile, task, modality)
    det, tau = fitted.detector, fitted.threshold
    rows, panels = [], {}
    for case, d in cases.items():
        rs = rollouts[case]
        scores = [checked_scores(detector, "score", r, det.score(r)) for r in rs]
        success = np.array([r.success for r in rs])
        onsets = np.array([r.disturbance_start for r in rs])
        end = onsets + d.duration if case == "slip" else None
        cb = {**base, "case": case, "disturbance": d.name}
        rows.append({**cb, "pool": "all", "metric": "threshold", "value": tau.value, "reason": tau.reason})
        rows += [{**cb, **r} for r in case_rows(case, scores, success, onsets, tau.value, end, within, tau.reason)]
        panels[case] = {"scores": scores, "success": success, "onset": int(np.median(onsets)),
                        "end": None if end is None else int(np.median(end)), "tau": tau.value,
                        "label": f"{case} ({d.name} at step {d.start})"}
    return rows, panels


def summary(path: Path, task: str, modality: str, policy_seed: int = 0):
    """Headline table for the CLI: per detector and case, mean over seeds (of the cell's policy
    `policy_seed`)."""
    from fgbench.results import read_table

    df = read_table(path)
    metrics = ["detected_fraction", "median_delay_steps", "pre_onset_alarm_fraction", "returns_below_tau_within_n"]
    df = df[(df.task == task) & (df.modality == modality) & (df.policy_seed == policy_seed) & df.metric.isin(metrics)]
    df = df[((df.case == "shift") & (df["pool"] == "failed")) | ((df.case == "slip") & (df["pool"] == "recovered"))]
    table = df.groupby(["detector", "case", "pool", "metric"])["value"].mean().unstack("metric")
    return table[[m for m in metrics if m in table.columns]]


@register_protocol
class Timing(Protocol):
    name = "timing"
    result_key = RESULT_KEY
    order = 30

    def jobs(self, profile: Profile, detectors: list[str] | None = None, seeds: list[int] | None = None) -> list[Job]:
        detectors = tuple(detectors or profile.detectors)
        seeds = tuple(range(profile.detector_seeds) if seeds is None else seeds)
        return [Job(self.name, t, m, detectors, seeds) for t, m in profile.cells(profile.timing_cells)]

    def run(self, job: Job, profile: Profile, workers: int | None = None, log=print, force: bool = False) -> Path:
        return run_timing(job.task, job.modality, list(job.detectors), profile, seeds=list(job.seeds),
                          workers=workers, log=log, policy_seed=job.policy_seed, **job.options)

    def summary(self, path: Path, job: Job):
        return (f"{job.title} timing (shift: failed rollouts; slip: recovered ones)  -> {path}\n"
                + summary(path, job.task, job.modality, job.policy_seed).round(3).to_string())

    def section(self, df, ref: dict, profile: str) -> list[str]:
        return _timing_section(df, profile)


def _timing_section(df, profile: str) -> list[str]:
    out = ["## Timing (the paper's Figure 3)", "",
           "`shift`: an object displaced at a fixed step; delay = first alarm at or after it, over the rollouts "
           "that then fail. `slip`: brief action noise; the share of rollouts that still succeed whose score "
           f"returns below τ. Mean over detector seeds{and_over_policies(df)}; figures in "
           f"`results/{profile}/figures/`.", ""]
    shift = df[(df.case == "shift") & (df.pool == "failed")]
    out += metric_table(shift, ["task", "modality", "detector"],
                         {"rollouts": "failed rollouts", "detected_fraction": "detected", "median_delay_steps":
                          "median delay (steps)", "pre_onset_alarm_fraction": "alarm before onset"})
    slip = df[(df.case == "slip") & (df.pool == "recovered")]
    if not slip.empty:
        out += metric_table(slip, ["task", "modality", "detector"],
                             {"rollouts": "recovered rollouts", "returns_below_tau_within_n": "score back below τ"})
    return out
