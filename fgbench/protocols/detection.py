"""The detection protocol: every detector trained, calibrated and tested on the same rollouts.

Rollout sets (seeded, cached, fixed-length by default so length carries no label):
    train  in-domain rollouts; detectors fit on their successes (oracles also see the failures)
    calib  in-domain rollouts; their successes set the alarm threshold (split conformal, level α)
    test   `test_rollouts` per condition: every variant of the task, and every disturbance in-domain

Label = task failure (1) / success (0); a rollout's score is the max of its per-step scores.
Pools: `pooled` (all test rollouts), `<cond>_vs_in_domain` (that condition's failures against
in-domain successes: "did something change") and `<cond>_within` (failures against successes of
the same condition: failure prediction proper). Pools with fewer than MIN_CLASS_COUNT of either
class are flagged insufficient and are not ranked.
"""

from __future__ import annotations

import inspect
import json
import pickle
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

import numpy as np

from fgbench import cache, metrics as M
from fgbench.data import Rollout
from fgbench.detector import Detector, get_detector
from fgbench.errors import FgbenchError, one_line
from fgbench.parallel import one_torch_thread, run_parallel
from fgbench.pipeline import ensure_policy
from fgbench.profile import Profile
from fgbench.provenance import provenance
from fgbench.results import results_dir, upsert_rows
from fgbench.rollout import CollectConfig, collect, load_rollouts
from fgbench.taskspec import IN_DOMAIN, get_task

SEED_BASE = {"train": 10_000, "calib": 20_000, "test": 30_000}  # disjoint seed ranges per split
MIN_CLASS_COUNT = 20
PREFIX_QUANTILES = (0.25, 0.5, 0.75)
LATENCY_STEPS = 100
RESULT_KEY = ["task", "modality", "detector", "seed", "pool", "metric"]


@dataclass
class RolloutSets:
    train: list[Rollout]
    calib: list[Rollout]
    test: list[Rollout]
    files: dict[str, str]  # split/condition -> file hash
    policy_path: str = ""  # the policy checkpoint the rollouts came from
    skipped: dict[str, str] = field(default_factory=dict)  # test condition -> why it has no rollouts

    @property
    def conditions(self) -> list[str]:
        return list(dict.fromkeys(r.condition for r in self.test))


def collect_sets(task: str, modality: str, profile: Profile, workers: int | None = None,
                 include_test: bool = True) -> RolloutSets:
    """The train, calib and (unless include_test=False: the restart and timing protocols need only
    a fitted, calibrated detector) test sets of (task, modality), collected or found in the cache."""
    spec = get_task(task)
    policy = ensure_policy(task, modality, n_demos=profile.demos, workers=workers,
                           **profile.policy_config.get(modality, {}))
    common = dict(fixed_length=True, horizon=profile.horizon.get(task),
                  record_frames=profile.record_frames or modality == "image")
    files, loaded = {}, {}
    plan = [("train", IN_DOMAIN, None, profile.train_rollouts), ("calib", IN_DOMAIN, None, profile.calib_rollouts)]
    skipped = {}
    planned = {}  # (what a low-dim policy sees, disturbance) -> the condition that collects it
    for c in spec.conditions if include_test else ():
        variant, disturbance = spec.split_condition(c)
        if modality == "low_dim" and not common["record_frames"]:
            # Same seeds, same observations: a variant that differs from an earlier condition only in
            # appearance would copy its rollouts and count each outcome twice in the pooled set.
            same_as = planned.setdefault((spec.variant(variant).dynamics, disturbance), c)
            if same_as != c:
                skipped[c] = (f"differs from {same_as} only in appearance: a low_dim policy's rollouts are "
                              f"identical to {same_as}'s (record_frames = true keeps it, for image detectors)")
                continue
        plan.append(("test", variant, disturbance, profile.test_rollouts))
    for split, variant, disturbance, n in plan:
        config = CollectConfig(task, modality, variant, n=n, seed=SEED_BASE[split], disturbance=disturbance, **common)
        path = collect(policy, config, workers=workers)
        key = split if split != "test" else f"test/{config.condition}"
        files[key] = cache.file_hash(path)
        loaded[key] = load_rollouts(path, with_frames=common["record_frames"])
    test = [r for k, rs in loaded.items() if k.startswith("test/") for r in rs]
    files["policy"] = cache.file_hash(policy)
    return RolloutSets(loaded["train"], loaded["calib"], test, files, policy_path=str(policy), skipped=skipped)


def _pools(test: list[Rollout]) -> dict[str, np.ndarray]:
    """Pool name -> indices into `test`."""
    cond = np.array([r.condition for r in test])
    fail = np.array([not r.success for r in test])
    pools = {"pooled": np.arange(len(test))}
    for c in dict.fromkeys(cond):
        if c != IN_DOMAIN:
            pools[f"{c}_vs_in_domain"] = np.flatnonzero((cond == c) & fail | (cond == IN_DOMAIN) & ~fail)
        pools[f"{c}_within"] = np.flatnonzero(cond == c)
    return pools


def _metric_rows(labels, step_scores, threshold: float, cutoffs: dict[str, int], warmup: int = 0) -> dict[str, M.Value]:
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
    return out


@dataclass
class Calibrated:
    """A detector fitted on the training rollouts, with its alarm threshold from the calibration successes."""

    detector: Detector
    threshold: M.Value  # tau: alarm when a step's score > tau
    calib_scores: np.ndarray  # max score of each calibration success
    fit_seconds: float
    training_rollouts: int  # how many rollouts it was fitted on
    path: Path | None = None  # the cached pickle (calibrated_detector), for worker processes


def fit_and_calibrate(detector: str, seed: int, sets: RolloutSets, profile: Profile) -> Calibrated:
    """Fit `detector` (seed `seed`, the profile's config) on the training successes (all training
    rollouts for oracles) and set tau = the split-conformal threshold, at level `profile.alpha`, of the
    calibration successes' max scores. The one definition of tau every protocol uses. One torch
    thread, wherever it runs: a fit's floats then do not depend on --workers or on which protocol
    fitted (and cached) it first."""
    cls = get_detector(detector)
    config = profile.detector_config.get(detector, {})
    det = cls(seed=seed, **config)
    train = sets.train if cls.traits(**config).needs_failures else [r for r in sets.train if r.success]
    calib = [r for r in sets.calib if r.success]
    with one_torch_thread():
        start = time.perf_counter()
        det.fit(train)
        fit_seconds = time.perf_counter() - start
        calib_max = M.trajectory_scores([checked_scores(detector, "score", r, det.score(r)) for r in calib])
    tau = M.conformal_threshold(calib_max, profile.alpha)
    return Calibrated(det, tau, calib_max, fit_seconds, len(train))


def calibrated_detector(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str,
                        force: bool = False) -> Calibrated:
    """`fit_and_calibrate`, cached as a pickle under the training/calibration rollouts, policy,
    detector config, seed, alpha and code version: detection, restart, timing and ablation runs
    of the same detector share one fit, and restart workers load it from `path`."""
    config = profile.detector_config.get(detector, {})
    reason = get_detector(detector).unavailable_reason(**config)
    if reason is not None:
        raise FgbenchError(f"detector {detector!r} cannot run here: {reason}")
    path = detector_path(task, modality, detector, seed, sets.files, config, profile.alpha)

    def make(tmp: Path) -> None:
        fitted = fit_and_calibrate(detector, seed, sets, profile)
        payload = {"detector": fitted.detector, "threshold": fitted.threshold.value, "reason": fitted.threshold.reason,
                   "calib_scores": np.asarray(fitted.calib_scores), "fit_seconds": fitted.fit_seconds,
                   "training_rollouts": fitted.training_rollouts}
        with open(tmp, "wb") as f:
            pickle.dump(payload, f)

    payload = load_detector_payload(cache.ensure(path, make, force=force))
    return Calibrated(payload["detector"], M.Value(payload["threshold"], payload["reason"]), payload["calib_scores"],
                      payload["fit_seconds"], payload["training_rollouts"], path)


def detector_path(task: str, modality: str, detector: str, seed: int, files: dict[str, str], config: dict,
                  alpha: float) -> Path:
    """Where the fitted, calibrated detector of (task, modality, detector, seed) is cached: keyed by
    the training/calibration rollouts and policy (`files`: RolloutSets.files), config, alpha and the
    fit code's version. Read by calibrated_detector and `fgbench report`."""
    inputs = {k: v for k, v in files.items() if k in ("train", "calib", "policy")}
    return cache.artifact_path("detectors", f"{task}-{modality}-{detector}-s{seed}", inputs, config, alpha,
                               fit_version(detector), suffix=".pkl")


def load_detector_payload(path: str | Path) -> dict:
    with open(path, "rb") as f:  # our own cache artifact, written by calibrated_detector
        return pickle.load(f)


class DetectorOutputError(FgbenchError):
    """A detector returned scores the protocol cannot use; the message names the detector, the
    rollout, the step and the fix."""


# Streamed and batch scores of one rollout are the same numbers up to summation order: in float32
# networks that is ~1e-5 of the activations' scale (measured: simplenet on square differed by
# 1.5e-5 on scores of -0.35), so agreement is to 1e-4 of the rollout's largest score (at least 1).
STREAM_TOLERANCE = 1e-4


def first_disagreement(streamed: np.ndarray, batch: np.ndarray) -> int | None:
    """The first step whose two scores differ beyond STREAM_TOLERANCE, or None."""
    scale = max(1.0, float(np.max(np.abs(batch), initial=0.0)))
    differ = np.flatnonzero(~np.isclose(streamed, batch, rtol=0.0, atol=STREAM_TOLERANCE * scale))
    return int(differ[0]) if differ.size else None

ERROR_METRIC = "error"  # the metric of the one row that stands for an evaluation that raised


def _which(rollout: Rollout) -> str:
    return f"rollout seed {'?' if rollout.seed is None else rollout.seed} ({rollout.condition})"


def checked_scores(detector: str, method: str, rollout: Rollout, scores) -> np.ndarray:
    """`scores`, the output of `<detector>.<method>` for `rollout`, as a float array, after
    checking that it holds one finite score per step."""
    where = f"the {len(rollout)}-step {_which(rollout)}"
    try:
        values = np.asarray(scores, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DetectorOutputError(f"{detector}.{method} returned {type(scores).__name__} for {where}, not numbers "
                                  f"({exc}); return one float per step") from None
    if values.shape != (len(rollout),):
        raise DetectorOutputError(f"{detector}.{method} returned {values.shape[0] if values.ndim else 'a scalar'} "
                                  f"score(s) of shape {values.shape} for {where}; return one score per step, shape "
                                  f"({len(rollout)},)")
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise DetectorOutputError(f"{detector}.{method} returned {values[bad[0]]} at step {bad[0]} of {where} "
                                  f"({bad.size} non-finite scores); scores must be finite numbers")
    return values


def check_streaming(detector: str, det: Detector, rollout: Rollout, batch: np.ndarray, steps: int) -> float:
    """Stream the first `steps` steps of `rollout` through reset/step, check them against the
    batch scores `det.score` gave, and return the milliseconds per streamed step."""
    det.reset()
    streamed = []
    start = time.perf_counter()
    for t in range(steps):
        streamed.append(det.step(rollout.frame(t)))
    ms = (time.perf_counter() - start) * 1000 / max(steps, 1)
    streamed = np.asarray(streamed, dtype=np.float64)
    t = first_disagreement(streamed, batch[:steps])
    if t is not None:
        raise DetectorOutputError(
            f"{detector}: step() gave {streamed[t]!r} at step {t} of {_which(rollout)}, score() gave "
            f"{batch[t]!r}; score(rollout) must equal streaming "
            "it through reset() and step()")
    return ms


def _base_row(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str) -> dict:
    config = profile.detector_config.get(detector, {})
    return {"task": task, "modality": modality, "profile": profile.name, "detector": detector, "seed": seed,
            "detector_config": json.dumps(config, sort_keys=True), "rollout_files": json.dumps(sets.files)}


def error_rows(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str,
               exc: BaseException) -> list[dict]:
    """The row that stands for an evaluation that raised: metric `error`, the message as reason."""
    return [{**_base_row(detector, seed, sets, profile, task, modality), "pool": "all", "metric": ERROR_METRIC,
             "value": float("nan"), "reason": one_line(exc)}]


def evaluate(detector: str, seed: int, sets: RolloutSets, profile: Profile, task: str, modality: str,
             force: bool = False) -> list[dict]:
    """Fit one detector with one seed, score calib and test, and return tidy result rows."""
    cls = get_detector(detector)
    config = profile.detector_config.get(detector, {})
    base = _base_row(detector, seed, sets, profile, task, modality)
    reason = cls.unavailable_reason(**config)
    if reason is not None:
        return [{**base, "pool": "all", "metric": "not_run", "value": float("nan"), "reason": reason}]
    if cls.traits(**config).consumes == "images" and any(r.frames is None for r in sets.train[:1] + sets.test[:1]):
        return [{**base, "pool": "all", "metric": "not_run", "value": float("nan"),
                 "reason": "reads camera frames, but these rollouts have none: set record_frames = true in the profile"}]
    fitted = calibrated_detector(detector, seed, sets, profile, task, modality, force=force)
    det, tau, fit_seconds = fitted.detector, fitted.threshold, fitted.fit_seconds
    calib = [r for r in sets.calib if r.success]
    test_scores = [checked_scores(detector, "score", r, det.score(r)) for r in sets.test]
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
    rows += [
        {**base, "pool": "all", "metric": "threshold", "value": tau.value, "reason": tau.reason},
        {**base, "pool": "all", "metric": "calibration_successes", "value": float(len(calib)), "reason": ""},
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
    for pool, idx in _pools(sets.test).items():
        labels = labels_all[idx]
        n_fail, n_success = int(labels.sum()), int(len(labels) - labels.sum())
        counts = {"n_fail": n_fail, "n_success": n_success,
                  "insufficient": bool(min(n_fail, n_success) < MIN_CLASS_COUNT)}
        for metric, v in _metric_rows(labels, [test_scores[i] for i in idx], tau.value, cutoffs,
                                      profile.warmup_steps).items():
            rows.append({**base, "pool": pool, "metric": metric, "value": v.value, "reason": v.reason, **counts})
    _save_scores(task, modality, detector, seed, sets, test_scores, tau.value)
    return rows


def scores_path(task: str, modality: str, detector: str, seed: int, files: dict[str, str]) -> Path:
    """Where one evaluation's per-step test scores are cached (`files`: RolloutSets.files, as in the
    results rows' rollout_files); written by _save_scores, read by `fgbench report`."""
    return cache.artifact_path("scores", f"{task}-{modality}-{detector}-s{seed}", files, suffix=".npz")


def _save_scores(task, modality, detector, seed, sets: RolloutSets, scores, tau) -> None:
    """Per-step test scores, for plots (score curves, restart figures)."""
    def make(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(
                f, threshold=tau, success=np.array([r.success for r in sets.test]),
                condition=np.array([r.condition for r in sets.test]),
                **{f"scores_{i}": s for i, s in enumerate(scores)})

    cache.ensure(scores_path(task, modality, detector, seed, sets.files), make, force=True)


def _detector_modules(cls: type) -> list[ModuleType]:
    """The modules a detector's fit can depend on: those of its class and bases and, transitively,
    every module of the same packages (fgbench, a plug-in's own) that they import, such as the
    shared helpers in baselines/_features.py. Third-party libraries are versioned by provenance."""
    def top(name: str) -> str:
        return name.split(".")[0]

    roots = [sys.modules[c.__module__] for c in cls.__mro__ if c.__module__ in sys.modules]
    packages = {top(m.__name__) for m in roots} - set(sys.stdlib_module_names) - {"builtins"}
    seen: dict[str, ModuleType] = {}
    todo = [m for m in roots if top(m.__name__) in packages]
    while todo:
        module = todo.pop()
        if module.__name__ in seen:
            continue
        seen[module.__name__] = module
        for value in vars(module).values():
            name = value.__name__ if isinstance(value, ModuleType) else getattr(value, "__module__", None)
            if isinstance(name, str) and top(name) in packages and name in sys.modules and name not in seen:
                todo.append(sys.modules[name])
    return [seen[name] for name in sorted(seen)]


def _detector_sources(detector: str) -> list[str]:
    """Source of every module `_detector_modules` finds for a detector, in name order."""
    files = [inspect.getsourcefile(m) for m in _detector_modules(get_detector(detector))]
    return [Path(f).read_text() for f in files if f is not None]


def fit_version(detector: str) -> str:
    """Hash of the source a fitted, calibrated detector depends on: its class modules, the fit and
    calibration functions and the metrics they use. Scoring or metric changes elsewhere in this
    protocol then rescore cached fits instead of refitting them."""
    fit_code = [inspect.getsource(fn) for fn in (fit_and_calibrate, calibrated_detector, M.trajectory_scores,
                                                  M.conformal_threshold)]
    return cache.config_hash(_detector_sources(detector), fit_code)


def code_version(detector: str) -> str:
    """Hash of the source that decides a detector's result rows: its fit version, this protocol
    and the metrics. Part of every evaluation's cache key, so editing a detector or the protocol
    re-evaluates it instead of reusing rows under the new commit's name."""
    return cache.config_hash(fit_version(detector), Path(__file__).read_text(), Path(inspect.getsourcefile(M)).read_text())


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
    task, modality, detector, seed, profile, files, force = job
    if _WORKER_SETS.get("files") != files:  # one cell's rollouts at a time
        _WORKER_SETS.clear()
        sets = collect_sets(task, modality, profile, workers=1)  # every file is cached by now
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
    todo = [(task, modality, d, s, p, sets.files, force) for d, s, p in jobs
            if force or cache.check(evaluation_path(d, s, sets, p, task, modality)) is not None]
    failed: dict[tuple, list[dict]] = {}
    if todo:
        log(f"{task}/{modality}: fitting {len(todo)} detector x seed pairs")
        _WORKER_SETS.update(files=sets.files, sets=sets)  # jobs run in this process (workers=1) use these
        try:
            outcomes = run_parallel(_evaluate_job, todo, workers=workers, description=f"detectors {task}/{modality}")
        finally:
            _WORKER_SETS.clear()
        for job, rows in zip(todo, outcomes):
            if rows is not None:
                failed[(job[2], job[3], id(job[4]))] = rows
                log(f"error: {task}/{modality} {job[2]} seed {job[3]}: {rows[0]['reason']}")
    return [failed.get((d, s, id(p))) or json.loads(evaluation_path(d, s, sets, p, task, modality).read_text())
            for d, s, p in jobs]


def run_detection(task: str, modality: str, detectors: list[str], profile: Profile, seeds: list[int] | None = None,
                  workers: int | None = None, log=print, force: bool = False) -> Path:
    """Collect (or reuse) the rollout sets, evaluate every detector x seed, upsert the CSV."""
    spec = get_task(task)
    spec.modality(modality)
    for d in detectors:
        get_detector(d)  # fail fast on an unknown name, before any rollout
    sets = collect_sets(task, modality, profile, workers=workers)
    seeds = list(range(profile.detector_seeds)) if seeds is None else seeds
    jobs = [(d, s, profile) for d in detectors for s in seeds]
    out = results_dir() / profile.name / "detection.csv"
    prov = provenance()
    for rows in evaluate_grid(task, modality, sets, jobs, workers=workers, log=log, force=force):
        upsert_rows(out, [{**r, **prov} for r in rows], key=RESULT_KEY)
    return out


def errors(path: Path, task: str, modality: str, detectors: list[str],
           seeds: list[int] | None = None) -> list[tuple[str, int, str]]:
    """(detector, seed, message) of each evaluation of `detectors` (and `seeds`, None: any) in the
    cell whose row in the table at `path` (any protocol's results) is an `error`, once each; in the
    ablation table the detector is named with its ablation, `failguard (no_bce)`."""
    import pandas as pd

    df = pd.read_csv(path)
    df = df[(df.task == task) & (df.modality == modality) & df.detector.isin(detectors) & (df.metric == ERROR_METRIC)]
    if seeds is not None:
        df = df[df.seed.isin(seeds)]
    named = df.detector + (" (" + df.ablation.astype(str) + ")" if "ablation" in df.columns else "")
    return list(dict.fromkeys((name, int(r.seed), str(r.reason)) for name, r in zip(named, df.itertuples())))


def summary(path: Path, task: str, modality: str, detectors: list[str], pool: str = "pooled") -> list[dict]:
    """One row per detector for the CLI's closing table: AUROC and AUPRC mean and std over seeds
    (`pool`), how many seeds, and for a detector without scores why (`not run: ...`, `error: ...`)."""
    import pandas as pd

    df = pd.read_csv(path)
    df = df[(df.task == task) & (df.modality == modality) & df.detector.isin(detectors)]
    out = []
    for d in detectors:
        mine = df[df.detector == d]
        row = {"detector": d, "seeds": 0, "status": ""}
        for metric in ("auroc", "auprc"):
            values = mine[(mine.pool == pool) & (mine.metric == metric)].value
            row[metric] = (float(values.mean()), float(values.std()) if len(values) > 1 else float("nan"))
            row["seeds"] = max(row["seeds"], len(values))
        for metric in (ERROR_METRIC, "not_run"):
            why = mine[mine.metric == metric].reason
            if len(why):
                row["status"] = f"{metric.replace('_', ' ')}: {why.iloc[0]}"
        out.append(row)
    return out

