"""What every protocol shares: the rollout sets, the one fit-and-calibrate, the fitted-detector
store, and the checks on what a detector returns.

Rollout sets (seeded, cached, fixed-length by default so length carries no label):
    train  in-domain rollouts; detectors fit on their successes (oracles also see the failures)
    calib  in-domain rollouts; their successes set the alarm threshold (split conformal, level α)
    test   `test_rollouts` per condition: every variant of the task, and every disturbance in-domain;
           with the profile's `test_cap`, more seeded batches of that size until both classes
           reach MIN_CLASS_COUNT (`collect_plan`, `batch_stop`)
Every protocol collects through `collection_config`, so two protocols that need the same rollouts
find the same cache entry.

The store: a fitted, calibrated detector is cached as a pickle under `detector_path` (keyed by the
training and calibration rollouts, policy, config, alpha and the fit code's version), and a
detection evaluation's per-step test scores under `scores_path`; `fgbench report` reads both.
Imports of the simulator and the policy stay inside the functions that collect, so reading the
store (the report, the leaderboard) needs neither.
"""

from __future__ import annotations

import inspect
import pickle
import sys
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from types import ModuleType

import numpy as np

from fgbench import cache, metrics as M
from fgbench.data import IN_DOMAIN, Rollout, load_rollouts
from fgbench.detector import Detector, get_detector
from fgbench.errors import FgbenchError
from fgbench.parallel import one_torch_thread
from fgbench.profile import Profile
from fgbench.results import COLUMN_DEFAULTS
from fgbench.taskspec import get_task

# disjoint seed ranges per split; "dev" stands in for "test" on a profile's development split
SEED_BASE = {"train": 10_000, "calib": 20_000, "test": 30_000, "dev": 50_000}
MIN_CLASS_COUNT = 20  # a pool with fewer failures or successes is insufficient: shown, never ranked
ERROR_METRIC = "error"  # the metric of the one row that stands for an evaluation that raised
# Streamed and batch scores of one rollout are the same numbers up to summation order: in float32
# networks that is ~1e-5 of the activations' scale, so agreement is to 1e-4 of the rollout's
# largest score (at least 1).
STREAM_TOLERANCE = 1e-4


# -- rollout sets ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ConditionRollouts:
    """How one condition's test set (or the calibration set) came to be: `batches` seeded batches
    from seed `first_seed` (contiguous seeds), their outcomes and why no further batch was rolled out."""

    condition: str
    first_seed: int
    batches: int
    failures: int
    successes: int
    stop: str

    @property
    def rollouts(self) -> int:
        return self.failures + self.successes

    def describe(self) -> str:
        last = self.first_seed + self.rollouts - 1
        return (f"seeds {self.first_seed}-{last} ({self.batches} batch{'es' if self.batches > 1 else ''}): "
                f"{self.failures} failures, {self.successes} successes; {self.stop}")


@dataclass
class RolloutSets:
    train: list[Rollout]
    calib: list[Rollout]
    test: list[Rollout]
    files: dict[str, str]  # split/condition -> file hash
    policy_path: str = ""  # the policy checkpoint the rollouts came from
    skipped: dict[str, str] = field(default_factory=dict)  # test condition -> why it has no rollouts
    policy_seed: int = 0  # which of the profile's policies of the cell (policy_for)
    demos_source: str = COLUMN_DEFAULTS["demos_source"]  # what the policy learnt from (fgbench.pipeline)
    bundle: str = COLUMN_DEFAULTS["bundle"]  # the imported bundle the policy came from (manifest sha256), if any
    test_sets: dict[str, ConditionRollouts] = field(default_factory=dict)  # condition -> how its rollouts came to be
    first_batch: list[bool] = field(default_factory=list)  # per test rollout: in its condition's first batch (empty: all)
    calib_set: ConditionRollouts | None = None  # how the calibration rollouts came to be

    @property
    def conditions(self) -> list[str]:
        return list(dict.fromkeys(r.condition for r in self.test))


def collection_config(task: str, modality: str, profile: Profile, split: str, variant: str = IN_DOMAIN,
                      disturbance: str | None = None, n: int | None = None):
    """The CollectConfig of one split's rollouts ("train", "calib" or "test") of one condition: the
    one definition every protocol collects with. "test" rollouts come from the profile's split
    (`Profile.split`: the dev split's seeds are its own). `n` defaults to the profile's size of that split."""
    from fgbench.rollout import CollectConfig

    size = {"train": profile.train_rollouts, "calib": profile.calib_rollouts, "test": profile.test_rollouts}
    return CollectConfig(task, modality, variant, n=size[split] if n is None else int(n),
                         seed=SEED_BASE[profile.split if split == "test" else split],
                         disturbance=disturbance, fixed_length=True, horizon=profile.horizon.get(task),
                         record_frames=records_frames(profile, modality))


def records_frames(profile: Profile, modality: str) -> bool:
    """Whether rollouts keep the detector camera's frames: always for image policies."""
    return profile.record_frames or modality == "image"


def policy_for(task: str, modality: str, profile: Profile, workers: int | None = None, policy_seed: int = 0) -> Path:
    """The profile's policy checkpoint of (task, modality) with training seed `policy_seed` (of
    range(profile.policy_seeds); added to a policy_config seed), trained (from demos) if not cached.
    Every policy of a cell trains on the same demos."""
    from fgbench.pipeline import ensure_policy

    if not 0 <= policy_seed < profile.policy_seeds:
        raise FgbenchError(f"policy seed {policy_seed} is not one of the profile {profile.name!r}'s "
                           f"{profile.policy_seeds} (policy_seeds = {profile.policy_seeds})")
    return ensure_policy(task, modality, n_demos=profile.demos, workers=workers,
                         **policy_overrides(profile, modality, policy_seed))


def policy_overrides(profile: Profile, modality: str, policy_seed: int) -> dict:
    """The PolicyConfig overrides of the profile's policy `policy_seed` of a `modality` cell."""
    overrides = dict(profile.policy_config.get(modality, {}))
    overrides["seed"] = int(overrides.get("seed", 0)) + policy_seed
    return overrides


def collect_condition(policy: str | Path, config, workers: int | None = None) -> tuple[list[Rollout], str]:
    """The rollouts of one CollectConfig (collected, or found in the cache) and their file's hash."""
    from fgbench.rollout import collect

    path = collect(policy, config, workers=workers)
    return load_rollouts(path, with_frames=config.record_frames), cache.file_hash(path)


def rollout_plan(task: str, modality: str, profile: Profile, include_test: bool = True) -> tuple[dict, dict[str, str]]:
    """The rollouts a cell's policy meets: {"train" | "calib" | "test/<condition>": CollectConfig}
    and {test condition: why it has none}. Every policy of the cell meets the same seeded episodes."""
    spec = get_task(task)
    frames = records_frames(profile, modality)
    plan = [("train", IN_DOMAIN, None), ("calib", IN_DOMAIN, None)]
    skipped = {}
    planned = {}  # (what a low-dim policy sees, disturbance) -> the condition that collects it
    for c in spec.conditions if include_test else ():
        variant, disturbance = spec.split_condition(c)
        if modality == "low_dim" and not frames:
            # Same seeds, same observations: a variant that differs from an earlier condition only in
            # appearance would copy its rollouts and count each outcome twice in the pooled set.
            same_as = planned.setdefault((spec.variant(variant).dynamics, disturbance), c)
            if same_as != c:
                skipped[c] = (f"differs from {same_as} only in appearance: a low_dim policy's rollouts are "
                              f"identical to {same_as}'s (record_frames = true keeps it, for image detectors)")
                continue
        plan.append(("test", variant, disturbance))
    configs = {}
    for split, variant, disturbance in plan:
        config = collection_config(task, modality, profile, split, variant, disturbance)
        configs[split if split != "test" else f"test/{config.condition}"] = config
    return configs, skipped


def batch_stop(failures: int, successes: int, cap: int | None) -> str | None:
    """Why a condition's test set, with these outcomes so far, gets no further batch (None: roll out
    another). It stops when both classes reach MIN_CLASS_COUNT, at `cap` rollouts (None: after the
    first batch), when every outcome so far is one class, and when even an optimistic projection
    (one more of the rarer class than seen) needs more than `cap` rollouts to reach the floor. It
    reads outcomes only, never a detector's score, so it favours no detector."""
    n, floor = failures + successes, MIN_CLASS_COUNT
    rarer, rare_count = ("failures", failures) if failures <= successes else ("successes", successes)
    if cap is None:
        return "fixed size (the profile sets no test_cap)"
    if min(failures, successes) >= floor:
        return f"both classes reached {floor}"
    if n >= cap:
        return f"the cap of {cap} rollouts reached"
    if rare_count == 0:
        return f"all {n} rollouts {'succeeded' if failures == 0 else 'failed'}: this condition has one class"
    return _beyond_cap(rare_count, rarer, n, floor, cap)


def _beyond_cap(count: int, what: str, rollouts: int, need: int, cap: int) -> str | None:
    """Why another batch is pointless: even one more of `what` than the `count` seen in `rollouts`
    (an optimistic projection) needs more than `cap` rollouts to reach `need` of them; else None."""
    if rollouts * need / (count + 1) > cap:
        return (f"{count} {what} in {rollouts}: {need} would take about {round(rollouts * need / count)} rollouts, "
                f"beyond the cap of {cap}")
    return None


def calib_stop(failures: int, successes: int, alpha: float, cap: int | None) -> str | None:
    """Why the calibration set, with these outcomes so far, gets no further batch (None: roll out
    another). It grows until its successes give a finite threshold at `alpha`
    (M.min_calibration_successes) or it holds `cap` rollouts (None: after the first batch), and
    stops early when no success so far, or an optimistic projection, says the cap cannot get there."""
    need, rollouts = M.min_calibration_successes(alpha), failures + successes
    if cap is None:
        return "fixed size (the profile sets no calib_cap)"
    if successes >= need:
        return f"{successes} successes: enough for a finite threshold at alpha={alpha} (>= {need})"
    if rollouts >= cap:
        return f"the cap of {cap} rollouts reached with {successes} successes (alpha={alpha} needs {need})"
    if successes == 0:
        return f"no success in {rollouts} rollouts"
    return _beyond_cap(successes, "successes", rollouts, need, cap)


def collect_plan(policy: str | Path, task: str, modality: str, profile: Profile, workers: int | None = None,
                 include_test: bool = True) -> tuple[dict, dict[str, Path], dict[str, ConditionRollouts], dict[str, str]]:
    """The rollout files of the cell's `rollout_plan` for `policy`, collected or found in the cache,
    with the calibration set and each test condition grown batch by batch while `calib_stop` and
    `batch_stop` say so (the profile's calib_cap and test_cap): {key: CollectConfig}, {key: file},
    {"calib" | "test/<condition>": ConditionRollouts}, {condition: why skipped}. Batch k > 0 of a
    key has the key "<key>#k" and the seeds after batch k-1's; the outcomes decide, so every run
    (and a bundle's import) grows the same batches."""
    from fgbench.hdf5io import read_episode_attrs  # h5py: not imported by readers of results
    from fgbench.rollout import collect

    planned, skipped = rollout_plan(task, modality, profile, include_test)
    configs, paths, grown = {}, {}, {}
    for key, config in planned.items():
        configs[key], paths[key] = config, collect(policy, config, workers=workers)
        if key == "calib":
            cap, stop = profile.calib_cap, partial(calib_stop, alpha=profile.alpha, cap=profile.calib_cap)
        elif key.startswith("test/"):
            cap, stop = profile.test_cap, partial(batch_stop, cap=profile.test_cap)
        else:
            continue
        outcomes = [bool(o["success"]) for o in read_episode_attrs(paths[key])]
        batches = 1
        while (why := stop(outcomes.count(False), outcomes.count(True))) is None:
            more = replace(config, seed=config.seed + len(outcomes), n=min(config.n, cap - len(outcomes)))
            more_key = f"{key}#{batches}"
            configs[more_key], paths[more_key] = more, collect(policy, more, workers=workers)
            outcomes += [bool(o["success"]) for o in read_episode_attrs(paths[more_key])]
            batches += 1
        grown[key] = ConditionRollouts(config.condition, config.seed, batches, outcomes.count(False),
                                       outcomes.count(True), why)
    return configs, paths, grown, skipped


def split_of(key: str) -> str:
    """The split of a rollout-plan key: "train", "calib" or "test/<condition>" ("calib#1" -> "calib")."""
    return key.split("#")[0]


def fit_inputs(files: dict[str, str]) -> dict[str, str]:
    """The entries of RolloutSets.files a fitted, calibrated detector depends on: the policy and
    the training and calibration rollouts (every calibration batch)."""
    return {k: v for k, v in files.items() if k == "policy" or split_of(k) in ("train", "calib")}


def collect_sets(task: str, modality: str, profile: Profile, workers: int | None = None,
                 include_test: bool = True, policy_seed: int = 0) -> RolloutSets:
    """The train, calib and (unless include_test=False: the restart and timing protocols need only
    a fitted, calibrated detector) test sets of (task, modality) for the cell's policy `policy_seed`,
    collected or found in the cache (`collect_plan`)."""
    policy = policy_for(task, modality, profile, workers, policy_seed)
    configs, paths, grown, skipped = collect_plan(policy, task, modality, profile, workers, include_test)
    files, loaded = {}, {}
    for key, config in configs.items():
        loaded[key] = load_rollouts(paths[key], with_frames=config.record_frames)
        files[key] = cache.file_hash(paths[key])
    calib = [r for k, rs in loaded.items() if split_of(k) == "calib" for r in rs]
    test = [r for k, rs in loaded.items() if k.startswith("test/") for r in rs]
    first_batch = [k.count("#") == 0 for k, rs in loaded.items() if k.startswith("test/") for r in rs]
    test_sets = {record.condition: record for key, record in grown.items() if key.startswith("test/")}
    files["policy"] = cache.file_hash(policy)
    from fgbench.bundle import bundle_of
    from fgbench.pipeline import demos_source

    return RolloutSets(loaded["train"], calib, test, files, policy_path=str(policy), skipped=skipped,
                       policy_seed=policy_seed, demos_source=demos_source(policy), bundle=bundle_of(policy),
                       test_sets=test_sets, first_batch=first_batch, calib_set=grown.get("calib"))


# -- fitting, calibrating, and the fitted-detector store ----------------------------------------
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
    inputs = fit_inputs(files)
    return cache.artifact_path("detectors", f"{task}-{modality}-{detector}-s{seed}", inputs, config, alpha,
                               fit_version(detector), suffix=".pkl")


def load_detector_payload(path: str | Path) -> dict:
    with open(path, "rb") as f:  # our own cache artifact, written by calibrated_detector
        return pickle.load(f)


def scores_path(task: str, modality: str, detector: str, seed: int, files: dict[str, str]) -> Path:
    """Where one evaluation's per-step test scores are cached (`files`: RolloutSets.files, as in the
    results rows' rollout_files); written by _save_scores, read by `fgbench report`."""
    return cache.artifact_path("scores", f"{task}-{modality}-{detector}-s{seed}", files, suffix=".npz")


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


# -- what a detector returns ---------------------------------------------------------------------
class DetectorOutputError(FgbenchError):
    """A detector returned scores the protocol cannot use; the message names the detector, the
    rollout, the step and the fix."""


def first_disagreement(streamed: np.ndarray, batch: np.ndarray) -> int | None:
    """The first step whose two scores differ beyond STREAM_TOLERANCE, or None."""
    scale = max(1.0, float(np.max(np.abs(batch), initial=0.0)))
    differ = np.flatnonzero(~np.isclose(streamed, batch, rtol=0.0, atol=STREAM_TOLERANCE * scale))
    return int(differ[0]) if differ.size else None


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


def not_run_reason(detector: str, profile: Profile, sets: RolloutSets | None = None) -> str | None:
    """Why `detector` (with the profile's config) cannot be evaluated here, or None: it says it
    cannot run on this machine (weights missing, say), it reads frames or action chunks these
    rollouts lack, the policy succeeded in none of its training or calibration rollouts, or it is
    an oracle and the policy failed in none of its training rollouts."""
    cls = get_detector(detector)
    config = profile.detector_config.get(detector, {})
    reason = cls.unavailable_reason(**config)
    for split in ("train", "calib"):
        pool = getattr(sets, split) if sets is not None else None
        if reason is None and pool and not any(r.success for r in pool):
            # not the detector's fault, and no rerun changes it: a stronger policy or more rollouts does
            reason = (f"policy {sets.policy_seed} succeeded in none of its {len(pool)} {split} rollouts, and "
                      f"detectors {'train' if split == 'train' else 'set their threshold'} on successes: "
                      f"raise the profile's {split}_rollouts or train a stronger policy")
    if reason is None and sets is not None and cls.traits(**config).needs_failures and sets.train \
            and all(r.success for r in sets.train):
        reason = (f"an oracle trains on failures too, and policy {sets.policy_seed} failed in none of its "
                  f"{len(sets.train)} train rollouts: raise the profile's train_rollouts")
    if reason is None and sets is not None and cls.traits(**config).consumes == "images" and \
            any(r.frames is None for r in sets.train[:1] + sets.test[:1]):
        reason = "reads camera frames, but these rollouts have none: set record_frames = true in the profile"
    if reason is None and sets is not None and cls.traits(**config).consumes == "action_chunks" and \
            any(r.action_chunks is None for r in sets.train[:1] + sets.test[:1]):
        reason = ("not applicable: it compares the overlapping action chunks a policy predicts at consecutive "
                  "steps, and this policy predicts one action per step (a policy with action_chunk > 1 in its "
                  "task file's [policy.<modality>] records its chunks)")
    return reason


# -- reading results ----------------------------------------------------------------------------
def errors(path: Path, task: str, modality: str, detectors: list[str],
           seeds: list[int] | None = None, policy_seed: int | None = None) -> list[tuple[str, int, str]]:
    """(detector, seed, message) of each evaluation of `detectors` (and `seeds`, `policy_seed`;
    None: any) in the cell whose row in the table at `path` (any protocol's results) is an
    `error`, once each; in the ablation table the detector is named with its ablation,
    `failguard (no_bce)`."""
    from fgbench.results import read_table

    df = read_table(path)
    df = df[(df.task == task) & (df.modality == modality) & df.detector.isin(detectors) & (df.metric == ERROR_METRIC)]
    if seeds is not None:
        df = df[df.seed.isin(seeds)]
    if policy_seed is not None:
        df = df[df.policy_seed == policy_seed]
    named = df.detector + (" (" + df.ablation.astype(str) + ")" if "ablation" in df.columns else "")
    return list(dict.fromkeys((name, int(r.seed), str(r.reason)) for name, r in zip(named, df.itertuples())))
