"""The detection protocol: every detector trained, calibrated and tested on the same rollouts.

The rollout sets (train, calib, test) and the threshold tau are those of fgbench.protocols.common.
Label = task failure (1) / success (0); a rollout's score is the max of its per-step scores.
Pools: `pooled` (all test rollouts), `<cond>_vs_in_domain` (that condition's failures against
in-domain successes: "did something change") and `<cond>_within` (failures against successes of
the same condition: failure prediction proper). Pools with fewer than MIN_CLASS_COUNT of either
class are flagged insufficient and are not ranked.
"""

from __future__ import annotations

import inspect
import math
import json
from pathlib import Path
from typing import Callable

import numpy as np

from fgbench import cache, metrics as M
from fgbench.data import IN_DOMAIN, Rollout
from fgbench.detector import get_detector
from fgbench.errors import FgbenchError, one_line
from fgbench.parallel import one_torch_thread, submit_parallel
from fgbench.profile import Profile
from fgbench.protocols import common
from fgbench.protocols.base import Job, Protocol, register_protocol
from fgbench.protocols.common import (ERROR_METRIC, MIN_CLASS_COUNT, RolloutSets, calibrated_detector,
                                      check_streaming, checked_scores, collect_sets, detector_path, fit_version,
                                      not_run_reason, scores_path)
from fgbench.tables import Cell, detector_kind, fmt, labelled, mean_std, policy_count, table

PREFIX_QUANTILES = (0.25, 0.5, 0.75)
LATENCY_STEPS = 100
RESULT_KEY = ["task", "modality", "policy_seed", "detector", "seed", "pool", "metric"]


def _pools(test: list[Rollout], first_batch: list[bool] | None = None) -> dict[str, np.ndarray]:
    """Pool name -> indices into `test`. `pooled` holds each condition's first batch only
    (`first_batch`; None: every rollout is), so every condition weighs the same in it however many
    batches its within pool needed; the per-condition pools hold every batch."""
    cond = np.array([r.condition for r in test])
    fail = np.array([not r.success for r in test])
    first = np.ones(len(test), dtype=bool) if first_batch is None else np.asarray(first_batch, dtype=bool)
    pools = {"pooled": np.flatnonzero(first)}
    for c in dict.fromkeys(cond):
        if c != IN_DOMAIN:
            pools[f"{c}_vs_in_domain"] = np.flatnonzero((cond == c) & fail | (cond == IN_DOMAIN) & ~fail)
        pools[f"{c}_within"] = np.flatnonzero(cond == c)
    return pools


def _metric_rows(labels, step_scores, threshold: float, cutoffs: dict[str, int], warmup: int = 0,
                 band: M.Band | None = None) -> dict[str, M.Value]:
    traj = M.trajectory_scores(step_scores)
    out = {
        "auroc": M.auroc(labels, traj),
        "auprc": M.auprc(labels, traj),
        "prevalence": M.Value(M.prevalence(labels)),  # = the AUPRC of a detector that knows nothing
        "tpr_at_fpr_1": M.tpr_at_fpr(labels, traj, 0.01),
        "tpr_at_fpr_5": M.tpr_at_fpr(labels, traj, 0.05),
    }
    if np.isfinite(threshold):
        out.update(M.thresholded(labels, traj, threshold))
        out.update(M.detection_times(step_scores, labels, threshold))
    for name, cut in cutoffs.items():
        out[name] = M.auroc(labels, M.trajectory_scores(step_scores, upto=cut))
    if warmup > 0:  # diagnostics: how much of the ranking the first `warmup` steps decide
        late = M.trajectory_scores(step_scores, start=warmup)
        out["auroc_after_warmup"] = M.auroc(labels, late)
        out["auprc_after_warmup"] = M.auprc(labels, late)
        out["max_in_warmup_fraction"] = M.max_in_first_steps(step_scores, warmup)
    if band is not None:
        out.update(M.band_metrics(step_scores, labels, band))
    return out


def _base_row(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str) -> dict:
    config = profile.detector_config.get(detector, {})
    return {"task": task, "modality": modality, "policy_seed": sets.policy_seed, "demos_source": sets.demos_source,
            "bundle": sets.bundle, "profile": profile.results_name,
            "detector": detector, "detector_kind": get_detector(detector).traits(**config).kind, "seed": seed,
            "detector_config": json.dumps(config, sort_keys=True), "rollout_files": json.dumps(sets.files)}


def error_rows(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str,
               exc: BaseException) -> list[dict]:
    """The row that stands for an evaluation that raised: metric `error`, the message as reason."""
    return [{**_base_row(detector, seed, sets, profile, task, modality), "pool": "all", "metric": ERROR_METRIC,
             "value": float("nan"), "reason": one_line(exc)}]


def evaluate(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str,
             force: bool = False) -> list[dict]:
    """Fit one detector with one seed, score calib and test, and return tidy result rows."""
    base = _base_row(detector, seed, sets, profile, task, modality)
    reason = not_run_reason(detector, profile, sets)
    if reason is not None:
        return [{**base, "pool": "all", "metric": "not_run", "value": float("nan"), "reason": reason}]
    fitted = calibrated_detector(detector, seed, sets, profile, task, modality, force=force)
    det, tau, fit_seconds = fitted.detector, fitted.threshold, fitted.fit_seconds
    calib = [r for r in sets.calib if r.success]
    test_scores = [checked_scores(detector, "score", r, det.score(r)) for r in sets.test]
    # the second alarm rule: FAIL-Detect's time-varying band, from the same calibration successes
    band = M.conformal_band([checked_scores(detector, "score", r, det.score(r)) for r in calib], profile.alpha,
                            np.random.default_rng(seed))
    # per-step latency of streaming, as a monitor in the control loop would run it, on a rollout
    # whose streamed scores must equal its batch ones
    probe = sets.test[0]
    latency_ms = check_streaming(detector, det, probe, test_scores[0], min(LATENCY_STEPS, len(probe)))
    # common-prefix cut-offs: quantiles of the calibration successes' first-success times
    first = [r.first_success_step for r in calib if r.first_success_step is not None]
    cutoffs = {f"prefix_auroc_q{int(q * 100)}": int(np.quantile(first, q)) + 1 for q in PREFIX_QUANTILES} if first else {}

    labels_all = np.array([0 if r.success else 1 for r in sets.test])
    rows = [{**base, "pool": f"{c}_within", "metric": "condition_skipped", "value": float("nan"), "reason": why}
            for c, why in sets.skipped.items()]
    rows += [{**base, "pool": f"{c}_within", "metric": "test_rollouts", "value": float(record.rollouts),
              "reason": record.describe()} for c, record in sets.test_sets.items()]
    rows += [
        {**base, "pool": "all", "metric": "threshold", "value": tau.value, "reason": tau.reason},
        {**base, "pool": "all", "metric": "band_width", "value": band.width, "reason": band.reason},
        {**base, "pool": "all", "metric": "calibration_successes", "value": float(len(calib)),
         "reason": sets.calib_set.describe() if sets.calib_set else ""},
        {**base, "pool": "all", "metric": "step_latency_ms", "value": latency_ms, "reason": ""},
        {**base, "pool": "all", "metric": "fit_seconds", "value": fit_seconds, "reason": ""},
        {**base, "pool": "all", "metric": "training_rollouts", "value": float(fitted.training_rollouts), "reason": ""},
        {**base, "pool": "all", "metric": "warmup_steps", "value": float(profile.warmup_steps), "reason": ""},
    ]
    for name, cut in cutoffs.items():
        rows.append({**base, "pool": "all", "metric": f"{name}_cutoff_step", "value": float(cut), "reason": ""})
    # false alarms on OoD rollouts that still succeeded
    ood_ok = [i for i, r in enumerate(sets.test) if r.success and r.condition != IN_DOMAIN]
    if np.isfinite(tau.value) and ood_ok:
        rate = float(np.mean([M.trajectory_scores([test_scores[i]])[0] > tau.value for i in ood_ok]))
        rows.append({**base, "pool": "pooled", "metric": "ood_success_false_alarm_rate", "value": rate, "reason": ""})
    for pool, idx in _pools(sets.test, sets.first_batch or None).items():
        labels = labels_all[idx]
        n_fail, n_success = int(labels.sum()), int(len(labels) - labels.sum())
        counts = {"n_fail": n_fail, "n_success": n_success,
                  "insufficient": bool(min(n_fail, n_success) < MIN_CLASS_COUNT)}
        for metric, v in _metric_rows(labels, [test_scores[i] for i in idx], tau.value, cutoffs,
                                      profile.warmup_steps, band).items():
            rows.append({**base, "pool": pool, "metric": metric, "value": v.value, "reason": v.reason, **counts})
    _save_scores(task, modality, detector, seed, sets, test_scores, tau.value)
    return rows


def _save_scores(task, modality, detector, seed, sets: RolloutSets, scores, tau) -> None:
    """Per-step test scores, for plots (score curves, restart figures)."""
    def make(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(
                f, threshold=tau, success=np.array([r.success for r in sets.test]),
                condition=np.array([r.condition for r in sets.test]),
                **{f"scores_{i}": s for i, s in enumerate(scores)})

    cache.ensure(scores_path(task, modality, detector, seed, sets.files), make, force=True)


def code_version(detector: str) -> str:
    """Hash of the source that decides a detector's result rows: its fit version, this protocol,
    what protocols share and the metrics. Part of every evaluation's cache key, so editing a
    detector or the protocol re-evaluates it instead of reusing rows under the new commit's name."""
    return cache.config_hash(fit_version(detector), Path(__file__).read_text(),
                             *(Path(inspect.getsourcefile(m)).read_text() for m in (common, M)))


def evaluation_path(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str) -> Path:
    """Where `cached_evaluate` keeps one (detector, seed)'s rows: keyed by rollout files, detector
    config, alpha, warm-up and code version."""
    return cache.artifact_path("detections", f"{task}-{modality}-{detector}-s{seed}", sets.files,
                               profile.detector_config.get(detector, {}), profile.alpha, profile.warmup_steps,
                               code_version(detector), suffix=".json")


def cached_evaluate(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str,
                    force: bool = False, log=print) -> list[dict]:
    """`evaluate`, cached at `evaluation_path`."""
    def make(tmp: Path) -> None:
        log(f"{task}/{modality}: {detector} seed {seed}")
        tmp.write_text(json.dumps(evaluate(detector, seed, sets, profile, task, modality, force=force)))

    return json.loads(cache.ensure(evaluation_path(detector, seed, sets, profile, task, modality), make,
                                   force=force).read_text())


_WORKER_SETS: dict = {}  # a worker's rollout sets: {"files": RolloutSets.files, "sets": RolloutSets}


def _evaluate_job(job: tuple) -> list[dict] | None:
    """One (detector, seed) in a worker process: load the (cached) rollout sets, fit, score, and
    leave the rows at their cache path. A detector that raises gets its `error` row back instead
    (not cached: a rerun tries it again), so one broken detector stops none of the others."""
    task, modality, policy_seed, detector, seed, profile, files, force = job
    if _WORKER_SETS.get("files") != files:  # one cell's rollouts at a time
        _WORKER_SETS.clear()
        sets = collect_sets(task, modality, profile, workers=1, policy_seed=policy_seed)  # every file is cached by now
        if sets.files != files:
            raise FgbenchError(f"{task}/{modality}: a worker found other rollout files than the driver; "
                               "is FGBENCH_CACHE the same for both?")
        _WORKER_SETS.update(files=files, sets=sets)
    sets = _WORKER_SETS["sets"]
    try:
        with one_torch_thread():  # also the test scores: the same floats in a worker and in this process
            cached_evaluate(detector, seed, sets, profile, task, modality, force=force, log=lambda _: None)
    except Exception as exc:  # noqa: BLE001 - whatever a detector's own code raises is reported, not fatal
        return error_rows(detector, seed, sets, profile, task, modality, exc)
    return None


def evaluate_grid(task: str, modality: str, sets: RolloutSets, jobs: list[tuple[str, int, Profile]],
                  workers: int | None = None, log=print, force: bool = False) -> list[list[dict]]:
    """`cached_evaluate` for each (detector, seed, profile) of `jobs`, the uncached ones in
    parallel worker processes, one thread each like the rollouts: a fit is small-batch work that
    one thread does nearly as fast as two, so two fits at once take about half the time of two in
    turn. Returns each job's rows, in order: a job whose detector raised has its `error` row."""
    return submit_evaluations(task, modality, sets, jobs, workers=workers, log=log, force=force)()


def submit_evaluations(task: str, modality: str, sets: RolloutSets, jobs: list[tuple[str, int, Profile]],
                       workers: int | None = None, log=print, force: bool = False) -> Callable[[], list[list[dict]]]:
    """`evaluate_grid`, split: queue the uncached fits now and return the function that waits for
    them and returns the rows (so later work can start on the workers these fits leave free)."""
    todo = [(task, modality, sets.policy_seed, d, s, p, sets.files, force) for d, s, p in jobs
            if force or cache.check(evaluation_path(d, s, sets, p, task, modality)) is not None]
    if todo:
        log(f"{task}/{modality}: evaluating {len(todo)} detector x seed pairs")
    submitted = submit_parallel(_evaluate_job, todo, workers=workers, description=f"detectors {task}/{modality}")

    def finish() -> list[list[dict]]:
        failed: dict[tuple, list[dict]] = {}
        _WORKER_SETS.update(files=sets.files, sets=sets)  # jobs run in this process (workers=1) use these
        try:
            outcomes = submitted.results()
        finally:
            _WORKER_SETS.clear()
        for job, rows in zip(todo, outcomes):
            if rows is not None:
                failed[(job[3], job[4], id(job[5]))] = rows
                log(f"error: {task}/{modality} {job[3]} seed {job[4]}: {rows[0]['reason']}")
        return [failed.get((d, s, id(p))) or json.loads(evaluation_path(d, s, sets, p, task, modality).read_text())
                for d, s, p in jobs]

    return finish


def run_detection(task: str, modality: str, detectors: list[str], profile: Profile, seeds: list[int] | None = None,
                  workers: int | None = None, log=print, force: bool = False, policy_seed: int = 0) -> Path:
    """Collect (or reuse) the rollout sets of the cell's policy `policy_seed`, evaluate every
    detector x seed, upsert the CSV."""
    return start_detection(task, modality, detectors, profile, seeds, workers, log, force, policy_seed)()


def start_detection(task: str, modality: str, detectors: list[str], profile: Profile, seeds: list[int] | None = None,
                    workers: int | None = None, log=print, force: bool = False,
                    policy_seed: int = 0) -> Callable[[], Path]:
    """`run_detection` up to queuing the evaluations; returns the function that waits for them,
    upserts the CSV and returns its path. The fits need only the training and calibration
    rollouts, so they are queued before the test rollouts, which then run on the workers the
    short fits leave free while a long one (FailGuard's) goes on."""
    from fgbench.results import results_dir, upsert_rows
    from fgbench.taskspec import get_task

    spec = get_task(task)
    spec.modality(modality)
    for d in detectors:
        get_detector(d)  # fail fast on an unknown name, before any rollout
    seeds = list(range(profile.detector_seeds)) if seeds is None else seeds
    jobs = [(d, s, profile) for d in detectors for s in seeds]
    fitting = None if force else submit_fits(task, modality, collect_sets(
        task, modality, profile, workers=workers, include_test=False, policy_seed=policy_seed), jobs, workers, log)
    sets = collect_sets(task, modality, profile, workers=workers, policy_seed=policy_seed)
    evaluations = submit_evaluations(task, modality, sets, jobs, workers=workers, log=log, force=force)

    def finish() -> Path:
        from fgbench.provenance import provenance

        if fitting is not None:
            fitting()
        out = results_dir() / profile.results_name / "detection.csv"
        prov = provenance()
        for rows in evaluations():
            upsert_rows(out, [{**r, **prov} for r in rows], key=RESULT_KEY)
        return out

    return finish


def submit_fits(task: str, modality: str, sets: RolloutSets, jobs: list[tuple[str, int, Profile]],
                workers: int | None = None, log=print) -> Callable[[], None]:
    """Queue the fits (`calibrated_detector`) of `jobs` that are not cached yet, on the training and
    calibration sets `sets`, and return the function that waits for them; the evaluations find
    them cached. A fit that raises is left to its evaluation to report."""
    todo = [(task, modality, sets.policy_seed, d, s, p, sets.files) for d, s, p in jobs
            if not_run_reason(d, p, sets) is None
            and cache.check(detector_path(task, modality, d, s, sets.files, p.detector_config.get(d, {}), p.alpha))
            is not None]
    if todo:
        log(f"{task}/{modality}: fitting {len(todo)} detector x seed pairs")
    submitted = submit_parallel(_fit_job, todo, workers=workers, description=f"fits {task}/{modality}")

    def wait() -> None:
        _WORKER_SETS.update(files=sets.files, sets=sets)  # fits run in this process (workers=1) use these
        try:
            submitted.results()
        finally:
            _WORKER_SETS.clear()

    return wait


def _fit_job(job: tuple) -> None:
    """One (detector, seed)'s fit in a worker process, cached for its evaluation."""
    task, modality, policy_seed, detector, seed, profile, files = job
    if _WORKER_SETS.get("files") != files:
        _WORKER_SETS.clear()
        sets = collect_sets(task, modality, profile, workers=1, include_test=False, policy_seed=policy_seed)
        _WORKER_SETS.update(files=files, sets=sets)
    try:
        calibrated_detector(detector, seed, _WORKER_SETS["sets"], profile, task, modality)
    except Exception:  # noqa: BLE001 - its evaluation fits again and reports the error
        pass


def summary(path: Path, task: str, modality: str, detectors: list[str], pool: str = "pooled",
            policy_seed: int | None = None) -> list[dict]:
    """One row per detector for the CLI's closing table: AUROC and AUPRC mean and std
    (fgbench.tables.mean_std: over seeds, or over policies where the cell has several) in `pool`,
    how many evaluations, and for a detector without scores why (`not run: ...`, `error: ...`);
    `policy_seed`: that policy's rows only (None: all the cell's policies)."""
    from fgbench.results import read_table

    df = read_table(path)
    df = df[(df.task == task) & (df.modality == modality) & df.detector.isin(detectors)]
    if policy_seed is not None:
        df = df[df.policy_seed == policy_seed]
    out = []
    for d in detectors:
        mine = df[df.detector == d]
        row = {"detector": d, "seeds": 0, "status": ""}
        for metric in ("auroc", "auprc"):
            mean, std, n = mean_std(mine[(mine.pool == pool) & (mine.metric == metric)])
            row[metric] = (mean, std)
            row["seeds"] = max(row["seeds"], n)
        for metric in (ERROR_METRIC, "not_run"):
            why = mine[mine.metric == metric].reason
            if len(why):
                row["status"] = f"{metric.replace('_', ' ')}: {why.iloc[0]}"
        out.append(row)
    return out


def summary_table(rows: list[dict], title: str):
    """`summary` as a rich table: AUROC and AUPRC mean ± std over seeds, or why not scored."""
    from rich.markup import escape
    from rich.table import Table

    def value(mean_std) -> str:
        mean, std = mean_std
        if mean != mean:  # NaN: no score
            return ""
        return f"{mean:.3f}" + (f" ± {std:.3f}" if std == std else "")

    out = Table(title=title, title_justify="left")
    for col in ("detector", "AUROC", "AUPRC", "seeds", "status"):
        out.add_column(col, overflow="fold")
    for r in rows:
        status = r["status"] if len(r["status"]) <= 90 else r["status"][:87] + "..."
        out.add_row(r["detector"], value(r["auroc"]), value(r["auprc"]), str(r["seeds"]), escape(status))
    return out


@register_protocol
class Detection(Protocol):
    name = "detection"
    result_key = RESULT_KEY
    order = 0
    overlaps = True  # a cell's fits and scoring run while the next cell's rollouts start

    def jobs(self, profile: Profile, detectors: list[str] | None = None, seeds: list[int] | None = None) -> list[Job]:
        detectors = tuple(detectors or profile.detectors)
        seeds = tuple(range(profile.detector_seeds) if seeds is None else seeds)
        return [Job(self.name, task, modality, detectors, seeds)
                for modality in ("low_dim", "image") for task in profile.tasks(modality)]

    def run(self, job: Job, profile: Profile, workers: int | None = None, log=print, force: bool = False) -> Path:
        return self.start(job, profile, workers=workers, log=log, force=force)()

    def start(self, job: Job, profile: Profile, workers: int | None = None, log=print, force: bool = False):
        return start_detection(job.task, job.modality, list(job.detectors), profile, seeds=list(job.seeds),
                               workers=workers, log=log, force=force, policy_seed=job.policy_seed)

    def summary(self, path: Path, job: Job):
        return summary_table(summary(path, job.task, job.modality, list(job.detectors), policy_seed=job.policy_seed),
                             f"{job.title}: pooled test set  -> {path}")

    def section(self, df, ref: dict, profile: str) -> list[str]:
        return _detection_section(df, ref)


# -- the leaderboard section --------------------------------------------------------------------
def _detection_section(df, ref: dict) -> list[str]:
    out = ["## Detection", ""]
    cells = df[["task", "modality"]].drop_duplicates().sort_values(["modality", "task"]).values.tolist()
    out += _overview(df, cells, ref)
    for task, modality in cells:
        cell = Cell(df[(df.task == task) & (df.modality == modality)])
        out += _detection_cell(task, modality, cell, ref.get("detection", {}).get(modality, {}).get(task, {}))
    return out


def _scored_within_pools(cell: Cell) -> list[str]:
    """The cell's within-condition pools with at least MIN_CLASS_COUNT of each class."""
    return sorted(p for p in dict.fromkeys(cell.df.pool) if p.endswith("_within") and not cell.insufficient(p))


def _within_stat(cell: Cell, key: str, pools: list[str]) -> float:
    """`key`'s AUROC averaged over `pools` (each pool's mean over seeds and policies)."""
    values = [cell.stat(key, p, "auroc")[0] for p in pools]
    values = [v for v in values if not math.isnan(v)]
    return float(np.mean(values)) if values and len(values) == len(pools) else math.nan


def _overview(df, cells: list, ref: dict) -> list[str]:
    """Per cell, every detector's pooled AUROC (the paper's value in brackets) beside its mean
    AUROC over the cell's scored within-condition pools, with the policies and rollouts behind
    them; oracles (which train on failures too) in a table of their own."""
    detectors = list(dict.fromkeys(df[~df.metric.isin(["not_run", "error"])].detector))
    header = ["detector"] + [f"{t} / {m} {what}" for t, m in cells for what in ("pooled", "within")]
    by_cell = {(t, m): Cell(df[(df.task == t) & (df.modality == m)]) for t, m in cells}
    within_pools = {c: _scored_within_pools(cell) for c, cell in by_cell.items()}
    best_within = {c: max(((_within_stat(cell, k, within_pools[c]), k) for k in cell.keys() if cell.is_ranked(k)
                           and not math.isnan(_within_stat(cell, k, within_pools[c]))), default=(math.nan, None))[1]
                   for c, cell in by_cell.items()}
    rows, oracle_rows = [], []
    for d in detectors:
        row = [labelled(d, df)]
        for t, m in cells:
            cell = by_cell[(t, m)]
            paper = ref.get("detection", {}).get(m, {}).get(t, {}).get(d, {}).get("auroc")
            text = cell.text(d, "pooled", "auroc")
            if text != "–" and cell.best(cell.keys(), "pooled", "auroc") == d and not cell.insufficient("pooled"):
                text = f"**{text}**"
            if paper is not None:
                text += f" (paper {paper:.3f})"
            within = fmt(_within_stat(cell, d, within_pools[(t, m)])) if within_pools[(t, m)] else "–"
            row += [text, f"**{within}**" if best_within[(t, m)] == d and within != "–" else within]
        (oracle_rows if detector_kind(d, df) == "oracle" else rows).append(row)
    spread = ("mean ± std over detector seeds" if policy_count(df) == 1 else
              "mean ± std over policies, each policy's mean over detector seeds, and in brackets the std over "
              "detector seeds within a policy, where a cell has several policies")
    behind = []
    for (t, m), cell in by_cell.items():
        pooled = cell.counts("pooled")
        pools = within_pools[(t, m)]
        counts = [cell.counts(p) for p in pools]
        within = (", ".join(f"{p.removesuffix('_within')} ({f} / {s})" for p, (f, s, _) in zip(pools, counts))
                  if pools else f"none has {MIN_CLASS_COUNT} of each class yet")
        behind.append(f"- {t} / {m}: {cell.policies} polic{'y' if cell.policies == 1 else 'ies'}; pooled "
                      + (f"{pooled[0] + pooled[1]} test rollouts ({pooled[0]} failures)" if pooled else "no rollouts")
                      + f"; within: {within}")
    out = [f"### Overview: test-set AUROC, pooled ({spread}; paper's value in brackets) and within condition "
           f"(the mean over the cell's within-condition pools with at least {MIN_CLASS_COUNT} failures and "
           f"{MIN_CLASS_COUNT} successes: failure prediction among rollouts of the same condition)", "",
           *table(header, rows), "", "Behind each number (failures / successes per within pool, summed over "
           "policies):", "", *behind, ""]
    if oracle_rows:
        out += ["### Oracles: test-set AUROC of detectors trained on the policy's real failures too",
                "", "They learn from failures of the training rollouts, which a success-only method never sees, so "
                "they are never ranked against the table above; they show what failure data buys.", "",
                *table(header, oracle_rows), ""]
    return out


def _detection_cell(task: str, modality: str, cell: Cell, paper: dict) -> list[str]:
    out = [f"### {task} / {modality}", ""]
    counts = cell.counts("pooled")
    keys = cell.keys()
    if counts:
        n_fail, n_success, insufficient = counts
        prev = n_fail / (n_fail + n_success)
        flag = " — **insufficient: not ranked**" if insufficient else ""
        sets = "set" if cell.policies == 1 else f"sets of {cell.policies} policies (each its own rollouts)"
        out += [f"Pooled test {sets}: {n_fail} failures, {n_success} successes; prevalence {prev:.3f} "
                f"(= the AUPRC of a detector that knows nothing; chance AUROC 0.5){flag}.", ""]
    warmup = cell.stat(keys[0], "all", "warmup_steps")[0] if keys else math.nan
    if not math.isnan(warmup):
        out += [f"Warm-up diagnostics (not the ranking): *AUROC after warm-up* leaves the first {warmup:.0f} steps "
                f"out of each rollout's max; *max in warm-up* is the fraction of test rollouts whose max falls in "
                f"them. A large gap between the two AUROCs means the start of an episode, not what follows, "
                f"decides the score.", ""]
    best = {m: (None if cell.insufficient("pooled") else cell.best(keys, "pooled", m)) for m in ("auroc", "auprc")}
    header = ["detector", "AUROC", "AUPRC", "TPR@5%FPR", "FPR@τ", "TPR@τ", "bal. acc@τ", "first alarm (frac.)",
              "prefix AUROC (median success time)", "AUROC after warm-up", "max in warm-up", "OoD-success false alarms",
              "ms/step", "paper AUROC / AUPRC"]
    rows = []
    for k in keys:
        row = [labelled(k, cell.df)]
        for m in ("auroc", "auprc"):
            text = cell.text(k, "pooled", m)
            row.append(f"**{text}**" if best[m] == k and text != "–" else text)
        for m in ("tpr_at_fpr_5", "fpr", "tpr", "balanced_accuracy", "detection_fraction", "prefix_auroc_q50",
                  "auroc_after_warmup", "max_in_warmup_fraction", "ood_success_false_alarm_rate"):
            row.append(fmt(cell.stat(k, "pooled", m)[0], digits=2))
        row.append(fmt(cell.stat(k, "all", "step_latency_ms")[0], digits=2))
        p = paper.get(k)
        row.append(f"{p['auroc']:.3f} / {p['auprc']:.3f}" if p else "")
        rows.append(row)
    out += table(header, rows) + [""]
    out += _alarm_rule_table(cell, keys)
    out += _condition_table(cell, keys)
    out += _test_set_lines(cell)
    skipped = cell.df[cell.df.metric == "condition_skipped"].drop_duplicates("pool")
    if not skipped.empty:
        out += ["Conditions without test rollouts here:", ""]
        out += [f"- `{r.pool.removesuffix('_within')}`: {r.reason}" for r in skipped.itertuples()] + [""]
    not_run = cell.not_run()
    if not_run:
        out += ["Not run:", ""] + [f"- `{k}`: {why}" for k, why in not_run.items()] + [""]
    return out


def _alarm_rule_table(cell: Cell, keys: list[str]) -> list[str]:
    """The two alarm rules side by side on the pooled test set: one threshold τ on the running max,
    and FAIL-Detect's time-varying band, both calibrated on the same successes at the same α."""
    if not (cell.df.metric == "band_tpr").any():
        return []
    rules = {"threshold τ": ("tpr", "fpr", "balanced_accuracy", "detection_fraction"),
             "time-varying band": ("band_tpr", "band_tnr", "band_balanced_accuracy", "band_detection_fraction")}
    rows = []
    for k in keys:
        for rule, (tpr, neg, bal, frac) in rules.items():
            tnr = cell.stat(k, "pooled", neg)[0]
            tnr = 1 - tnr if neg == "fpr" else tnr
            rows.append([labelled(k, cell.df), rule, fmt(cell.stat(k, "pooled", tpr)[0], digits=2), fmt(tnr, digits=2),
                         fmt(cell.stat(k, "pooled", bal)[0], digits=2), fmt(cell.stat(k, "pooled", frac)[0], digits=2)])
    return ["Alarm rules on the pooled test set, both calibrated on the in-domain calibration successes at the "
            "same α: one threshold τ on the running max, or a threshold per step (FAIL-Detect's time-varying "
            "conformal band: mean and shape from 30 % of those successes, width from the rest). First alarm = "
            "mean first-alarm step over detected failures, as a fraction of the episode.", "",
            *table(["detector", "which alarm rule", "TPR", "TNR", "bal. acc", "first alarm (frac.)"], rows), ""]


def _test_set_lines(cell: Cell) -> list[str]:
    """How each condition's test rollouts were drawn (the `test_rollouts` rows): seeds, batches,
    counts and why no further batch was rolled out, per policy of the cell."""
    df = cell.df[cell.df.metric == "test_rollouts"]
    if df.empty:
        return []
    lines = [f"Test rollouts per condition (with the profile's test_cap, seeded batches until both classes "
             f"reach {MIN_CLASS_COUNT}, the cap, or the outcomes so far say the cap cannot get there):", ""]
    several = df.policy_seed.nunique() > 1
    for (policy, pool), rows in df.groupby(["policy_seed", "pool"], sort=True):
        who = f" (policy {policy})" if several else ""
        lines.append(f"- {pool.removesuffix('_within')}{who}: {rows.reason.iloc[0]}")
    lines.append("")
    # how the calibration set came to be (rows written before calib_cap existed have no reason)
    calib = cell.df[(cell.df.metric == "calibration_successes") & (cell.df.reason.fillna("") != "")]
    if not calib.empty:
        lines += ["Calibration rollouts, in-domain (with the profile's calib_cap, seeded batches until their "
                  "successes give a finite threshold τ or the cap):", ""]
        for policy, rows in calib.groupby("policy_seed", sort=True):
            lines.append(f"- {'policy ' + str(policy) if several else 'calib'}: {rows.reason.iloc[0]}")
        lines.append("")
    return lines


def _condition_table(cell: Cell, keys: list[str]) -> list[str]:
    """AUROC per failure source: its failures against in-domain successes, and within the condition."""
    pools = [p for p in dict.fromkeys(cell.df.pool) if p.endswith("_vs_in_domain") or p.endswith("_within")]
    if not pools:
        return []
    header = ["pool", "failures / successes"] + keys
    rows = []
    for pool in sorted(pools):
        c = cell.counts(pool)
        if c is None:
            continue
        n_fail, n_success, insufficient = c
        row = [pool, f"{n_fail} / {n_success}"]
        if insufficient:
            row += ["insufficient"] * len(keys)
        else:
            best = cell.best(keys, pool, "auroc")
            for k in keys:
                text = fmt(cell.stat(k, pool, "auroc")[0])
                row.append(f"**{text}**" if k == best and text != "–" else text)
        rows.append(row)
    return ["AUROC per failure source (`_vs_in_domain`: that condition's failures against in-domain "
            "successes; `_within`: failures against successes of the same condition). Pools with fewer "
            f"than {MIN_CLASS_COUNT} of either class read *insufficient*.", "", *table(header, rows), ""]
