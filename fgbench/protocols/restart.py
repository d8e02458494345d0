"""The restart protocol (the paper's Sec. 5.1 / 5.2.3, Table 2 and Figure 2).

An episode is seeded. With probability `p_disturb` (0.3, as in the paper) it draws one of the task's
declared disturbances (action noise, or an abrupt displacement of an object to an OoD state). The
detector monitors online (`reset()`, then `step(frame)` once per control step); when a step's score
exceeds tau the attempt is stopped, the environment is reset to a nominal state (a fresh in-domain
reset whose seed is derived from the episode seed and the attempt index) and the policy starts
again. At most `max_restarts` (2) restarts: an episode fails only if all its attempts fail.

    attempt        one policy run of at most `horizon` steps; it ends at success, at an alarm
                   (stopped: it counts as unsuccessful) or at the horizon (timed out)
    restart        happens only after an alarm; a timed-out attempt ends the episode (the monitor
                   never fired, so nothing triggers a restart), and so does an alarm on the last attempt
    tau            the detection protocol's threshold: split-conformal at level alpha over the
                   calibration successes (`common.fit_and_calibrate`), never tuned on restarts
    no monitor     the same episode seed run once to the horizon without stopping (attempt 0
                   unstopped); success without monitor is its outcome
    false stop     a stopped attempt that would have succeeded: the attempt is re-run with the same
                   seed without stopping (deterministic given the seed; its scores are checked to
                   replay the stopped run's exactly) and counted if the continuation succeeds
    settings       `paper`: the disturbance happens only in the first attempt (it does not recur
                   after a reset); `strict`: every attempt draws its disturbance anew with p_disturb

The attempt loop (`run_attempt`, `run_episode`) takes any env/policy/monitor with the small
interfaces below, so its bookkeeping is tested without MuJoCo.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
import typing
from typing import Sequence

import numpy as np

from fgbench import cache, metrics as M
from fgbench.cache import atomic_path
from fgbench.data import Frame
from fgbench.episode import EpisodeEnv, EpisodePolicy, run_steps
from fgbench.errors import FgbenchError, one_line
from fgbench.profile import Profile
from fgbench.protocols.base import Job, Protocol, register_protocol
from fgbench.protocols.common import (ERROR_METRIC, calibrated_detector, collect_sets, fit_inputs,
                                      load_detector_payload, not_run_reason)
from fgbench.sim import sim_key
from fgbench.tables import and_over_policies, metric_table, table
from fgbench.taskspec import DisturbanceSpec, get_task

SETTINGS = ("paper", "strict")
P_DISTURB = 0.3  # the paper's probability of a disturbance per rollout
MAX_RESTARTS = 2  # the paper's: three attempts in all
# episode i has seed base + i, per profile split: disjoint from the detection protocol's splits
EPISODE_SEED_BASE = {"test": 40_000, "dev": 60_000}
RESTART_SEED_STRIDE = 1_000_000  # attempt k > 0 of episode seed s resets the env with seed s + k * stride
DRAW_STREAM = 7  # rng stream of the disturbance draws, apart from the env's and the action noise's
RESULT_KEY = ["task", "modality", "policy_seed", "detector", "seed", "setting", "pool", "metric"]
POOLS = ("all", "disturbed", "undisturbed")  # by the first attempt's draw
# what a monitor that cannot fire (tau not finite) leaves at its no-monitor value; such rows say why
MONITOR_METRICS = ("success_rate_with_monitor", "improvement", "mean_attempts", "stop_rate", "stops_per_episode",
                   "stops", "false_stops", "attempt_stop_rate")


# -- the interfaces the attempt loop needs ----------------------------------------------------------
class AttemptEnv(EpisodeEnv, typing.Protocol):  # fgbench.envs.TaskEnv is one
    def reset(self, seed: int) -> dict: ...
    def frame(self) -> np.ndarray | None: ...


AttemptPolicy = EpisodePolicy


class Monitor(typing.Protocol):
    def reset(self) -> None: ...
    def step(self, frame: Frame) -> float: ...


# -- seeded plans ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class AttemptPlan:
    index: int  # 0 = the first attempt, k = after k restarts
    env_seed: int  # the reset's seed; the action noise is seeded by it too (fgbench.episode.noise_rng)
    disturbance: DisturbanceSpec | None


def attempt_seed(episode_seed: int, attempt: int) -> int:
    """The first attempt uses the episode seed; restart k resets with a derived fresh seed."""
    return int(episode_seed) + attempt * RESTART_SEED_STRIDE


def draw_disturbance(episode_seed: int, attempt: int, p: float,
                     disturbances: Sequence[DisturbanceSpec]) -> DisturbanceSpec | None:
    """With probability p one of `disturbances` (uniformly), else None; a pure function of its arguments."""
    if not disturbances:
        return None
    rng = np.random.default_rng([int(episode_seed), int(attempt), DRAW_STREAM])
    u, pick = rng.random(), int(rng.integers(len(disturbances)))
    return disturbances[pick] if u < p else None


def plan_attempts(episode_seed: int, disturbances: Sequence[DisturbanceSpec], p: float, setting: str,
                  max_restarts: int = MAX_RESTARTS) -> list[AttemptPlan]:
    """Every attempt an episode may need. The first attempt's draw is the same in both settings."""
    if setting not in SETTINGS:
        raise FgbenchError(f"restart setting {setting!r} unknown; choose from {SETTINGS}")
    plans = []
    for k in range(max_restarts + 1):
        recurs = k == 0 or setting == "strict"
        d = draw_disturbance(episode_seed, k, p, disturbances) if recurs else None
        plans.append(AttemptPlan(k, attempt_seed(episode_seed, k), d))
    return plans


# -- one attempt ----------------------------------------------------------------------------------
@dataclass
class AttemptResult:
    index: int
    env_seed: int
    disturbance: str  # "" if none
    onset: int  # the step the disturbance starts at, -1 if none
    stopped: bool  # the monitor fired (score > tau) and the attempt was stopped there
    stop_step: int  # step of the alarm, -1 if not stopped
    success: bool  # reached success before any alarm
    first_success_step: int  # -1 if none
    steps: int  # control steps executed
    scores: list[float] = field(default_factory=list)  # the monitor's score at each step it saw
    # filled for stopped attempts, from the same attempt re-run without stopping:
    continuation_success: bool | None = None
    continuation_first_success_step: int | None = None
    replay_matches: bool | None = None  # the re-run's scores equal the stopped run's up to the stop
    seconds: float = 0.0  # wall time of this attempt
    continuation_seconds: float = 0.0  # and of its unstopped re-run

    @property
    def false_stop(self) -> bool:
        return bool(self.stopped and self.continuation_success)


def run_attempt(env: AttemptEnv, policy: AttemptPolicy, monitor: Monitor | None, plan: AttemptPlan, horizon: int,
                tau: float, stop: bool = True, with_image: bool = False) -> AttemptResult:
    """Run one attempt: reset with the plan's seed and run the episode loop (fgbench.episode, the
    one rollout collection runs) with the plan's disturbance; the monitor scores each step's frame
    (features [h, a], obs, image) before its action is executed, so a stopped attempt (first score
    > tau, if `stop`) never executes the action that raised the alarm. It also ends at success or
    at the horizon."""
    start = time.perf_counter()
    obs = env.reset(plan.env_seed)
    if monitor is not None:
        monitor.reset()
    scores: list[float] = []
    stop_step, first_success = -1, -1

    def score(t, obs, action, h):
        nonlocal stop_step
        if monitor is None:
            return False
        features = np.concatenate([np.asarray(h).ravel(), np.asarray(action).ravel()]).astype(np.float32)
        frame = Frame(t=t, features=features, obs={k: v for k, v in obs.items() if not k.endswith("_image")},
                      image=env.frame() if with_image else None, action_chunk=policy.last_chunk)
        s = float(monitor.step(frame))
        scores.append(s)
        if stop and s > tau:
            stop_step = t
            return True
        return False

    def until_success(t, executed, reward, success):
        nonlocal first_success
        if success:
            first_success = t
        return success

    steps = run_steps(env, policy, obs, plan.disturbance, plan.env_seed, horizon, before_action=score,
                      after_step=until_success)
    d = plan.disturbance
    return AttemptResult(index=plan.index, env_seed=plan.env_seed, disturbance=d.name if d else "",
                         onset=d.start if d else -1, stopped=stop_step >= 0, stop_step=stop_step,
                         success=first_success >= 0, first_success_step=first_success, steps=steps, scores=scores,
                         seconds=time.perf_counter() - start)


# -- one episode ----------------------------------------------------------------------------------
def run_episode(env: AttemptEnv, policy: AttemptPolicy, monitor: Monitor | None, episode_seed: int,
                disturbances: Sequence[DisturbanceSpec], tau: float, horizon: int, setting: str = "paper",
                p: float = P_DISTURB, max_restarts: int = MAX_RESTARTS, with_image: bool = False,
                memo: dict | None = None) -> dict:
    """One episode of up to max_restarts + 1 attempts; returns its record (JSON-able).

    `memo` (a dict) shares attempts between calls: an attempt is a pure function of (seed,
    disturbance, stop), so the paper and strict settings of one episode share their first attempt.
    """
    memo = {} if memo is None else memo

    def attempt(plan: AttemptPlan, stop: bool) -> AttemptResult:
        key = (plan.env_seed, plan.disturbance.name if plan.disturbance else "", stop, horizon, tau)
        if key not in memo:
            memo[key] = run_attempt(env, policy, monitor, plan, horizon, tau, stop=stop, with_image=with_image)
        return replace(memo[key], index=plan.index, scores=list(memo[key].scores))

    attempts: list[AttemptResult] = []
    for plan in plan_attempts(episode_seed, disturbances, p, setting, max_restarts):
        res = attempt(plan, stop=True)
        if res.stopped:  # would it have succeeded? the same attempt, unstopped
            cont = attempt(plan, stop=False)
            res.continuation_success = cont.success
            res.continuation_first_success_step = cont.first_success_step
            res.replay_matches = bool(np.array_equal(cont.scores[: len(res.scores)], res.scores))
            res.continuation_seconds = cont.seconds
        attempts.append(res)
        if not res.stopped:  # success, or timed out without an alarm: no restart either way
            break
    first = attempts[0]
    no_monitor = first.continuation_success if first.stopped else first.success
    return {
        "seed": int(episode_seed),
        "setting": setting,
        "success": any(a.success for a in attempts),
        "no_monitor_success": bool(no_monitor),
        "n_attempts": len(attempts),
        "stops": sum(a.stopped for a in attempts),
        "false_stops": sum(a.false_stop for a in attempts),
        "replay_mismatches": sum(a.replay_matches is False for a in attempts),
        "disturbance": first.disturbance,
        "onset": first.onset,
        "attempts": [asdict(a) for a in attempts],
        # compute of this episode as if run alone (attempts shared through `memo` count in each setting)
        "seconds": float(sum(a.seconds + a.continuation_seconds for a in attempts)),
    }


# -- summaries ------------------------------------------------------------------------------------
def _rate(num: float, den: float, why: str) -> M.Value:
    return M.Value(num / den) if den else M.Value(float("nan"), why)


def summarise(episodes: list[dict]) -> dict[str, dict[str, M.Value]]:
    """Pool ('all', 'disturbed', 'undisturbed': by the first attempt's draw) -> metric -> value."""
    out = {}
    for pool in POOLS:
        eps = [e for e in episodes if pool == "all" or (pool == "disturbed") == bool(e["disturbance"])]
        n = len(eps)
        none = "no episodes in this pool"
        with_m = _rate(sum(e["success"] for e in eps), n, none)
        without = _rate(sum(e["no_monitor_success"] for e in eps), n, none)
        stops = sum(e["stops"] for e in eps)
        attempts = sum(e["n_attempts"] for e in eps)
        out[pool] = {
            "episodes": M.Value(float(n)),
            "success_rate_no_monitor": without,
            "success_rate_with_monitor": with_m,
            "improvement": M.Value(with_m.value - without.value, with_m.reason) if n else M.Value(float("nan"), none),
            "mean_attempts": _rate(attempts, n, none),
            "stop_rate": _rate(sum(e["stops"] > 0 for e in eps), n, none),  # episodes with at least one stop
            "stops_per_episode": _rate(stops, n, none),
            "stops": M.Value(float(stops)),
            "false_stops": M.Value(float(sum(e["false_stops"] for e in eps))),
            "false_stop_rate": _rate(sum(e["false_stops"] for e in eps), stops, "no stops"),  # of the stops
            "attempt_stop_rate": _rate(stops, attempts, none),  # of all attempts
            "replay_mismatches": M.Value(float(sum(e["replay_mismatches"] for e in eps))),
        }
    return out


# -- the worker -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RestartJob:
    policy_path: str
    detector_path: str  # the pickled fitted detector (from calibrated_detector)
    task: str
    modality: str
    episode_seed: int
    settings: tuple[str, ...]
    tau: float
    horizon: int
    p: float = P_DISTURB
    max_restarts: int = MAX_RESTARTS
    with_image: bool = False


_DETECTORS: dict[tuple, object] = {}


def restart_job(job: RestartJob) -> list[dict]:
    """One episode (in every requested setting) in a worker: policy, env and detector are cached per process."""
    from fgbench.envs import EnvConfig
    from fgbench.rollout import worker_state

    policy, env = worker_state(job.policy_path, EnvConfig(job.task, "in_domain", job.modality,
                                                           record_frames=job.with_image))
    key = (job.detector_path, Path(job.detector_path).stat().st_mtime_ns)
    if key not in _DETECTORS:
        _DETECTORS[key] = load_detector_payload(job.detector_path)["detector"]
    monitor = _DETECTORS[key]
    disturbances = list(env.spec.disturbances.values())
    memo: dict = {}
    return [run_episode(env, policy, monitor, job.episode_seed, disturbances, job.tau, job.horizon,
                        setting=s, p=job.p, max_restarts=job.max_restarts, with_image=job.with_image, memo=memo)
            for s in job.settings]


# -- the figure -----------------------------------------------------------------------------------
def pick_episode(episodes: list[dict]) -> dict | None:
    """The episode to draw: a restarted one that then succeeded, else any restarted one, else the first."""
    if not episodes:
        return None
    for want in (lambda e: e["stops"] > 0 and e["success"], lambda e: e["stops"] > 0, lambda e: True):
        for e in episodes:
            if want(e):
                return e


def plot_restart_episode(episode: dict, tau: float, path: Path, title: str = "") -> Path:
    """The score of one episode over its attempts, laid end to end, with the threshold, the
    disturbance onset, the stops (alarms) and the restarts (the paper's Figure 2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.4))
    offset = 0
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for a in episode["attempts"]:
        s = np.asarray(a["scores"], dtype=float)
        t = offset + np.arange(len(s))
        outcome = "success" if a["success"] else ("stopped" if a["stopped"] else "timed out")
        ax.plot(t, s, color=colours[a["index"] % len(colours)], lw=1.4,
                label=f"attempt {a['index'] + 1}: {outcome}" + (f" ({a['disturbance']})" if a["disturbance"] else ""))
        if a["onset"] >= 0 and a["onset"] < max(len(s), 1):
            ax.axvline(offset + a["onset"], color="tab:orange", ls=":", lw=1.2)
            ax.annotate(a["disturbance"], (offset + a["onset"], 1.0), xycoords=("data", "axes fraction"),
                        fontsize=7, color="tab:orange", ha="left", va="top", rotation=90)
        if a["stopped"]:
            ax.axvline(offset + a["stop_step"], color="tab:red", lw=1.2)
            ax.plot([offset + a["stop_step"]], [s[-1]], "x", color="tab:red", ms=8)
            tag = "stop (would have succeeded)" if a.get("continuation_success") else "stop"
            ax.annotate(tag, (offset + a["stop_step"], 0.02), xycoords=("data", "axes fraction"), fontsize=7,
                        color="tab:red", rotation=90, ha="right", va="bottom")
        if a["success"] and len(s):
            ax.plot([t[-1]], [s[-1]], "*", color="tab:green", ms=11)
        offset += len(s)
        if a["stopped"] and a is not episode["attempts"][-1]:
            ax.axvspan(offset - 0.5, offset + 0.5, color="0.8")  # the reset
    if math.isfinite(tau):
        ax.axhline(tau, color="k", ls="--", lw=1, label=f"threshold tau = {tau:.3g}")
        allv = np.concatenate([np.asarray(a["scores"], float) for a in episode["attempts"]] + [np.array([tau])])
        if tau > 0 and np.all(allv > 0) and allv.max() / tau > 20:  # distance scores can jump by orders of magnitude
            ax.set_yscale("log")
    ax.set_xlabel("control step (attempts end to end; grey = reset and restart)")
    ax.set_ylabel("failure score")
    ax.set_title(title or f"episode seed {episode['seed']} ({episode['setting']})", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path


# -- the protocol ---------------------------------------------------------------------------------
def restart_rows(episodes: list[dict], base: dict, tau: M.Value, wall_seconds: float,
                 shared_with: Sequence[str] = ()) -> list[dict]:
    shared = (f"one run for settings {', '.join(shared_with)} (they share first attempts)"
              if len(shared_with) > 1 else "")
    rows = [
        {**base, "pool": "all", "metric": "threshold", "value": tau.value, "reason": tau.reason},
        {**base, "pool": "all", "metric": "wall_seconds", "value": wall_seconds, "reason": shared},
        {**base, "pool": "all", "metric": "episode_seconds", "value": float(sum(e["seconds"] for e in episodes)),
         "reason": ""},
    ]
    never = "" if math.isfinite(tau.value) else f"tau is {tau.value} ({tau.reason}): the monitor never fires"
    for pool, metrics in summarise(episodes).items():
        for metric, v in metrics.items():
            reason = v.reason or (never if metric in MONITOR_METRICS else "")
            rows.append({**base, "pool": pool, "metric": metric, "value": v.value, "reason": reason})
    return rows


def run_restart(task: str, modality: str, detectors: list[str], profile: Profile, seeds: list[int] | None = None,
                settings: Sequence[str] = ("paper",), episodes: int | None = None, p: float = P_DISTURB,
                max_restarts: int = MAX_RESTARTS, workers: int | None = None, log=print, force: bool = False,
                policy_seed: int = 0) -> Path:
    """Restart experiment for each detector x seed x setting with the cell's policy `policy_seed`;
    upserts results/<profile>/restart.csv, caches per-episode detail, and draws one restarted
    episode per detector (of the first policy)."""
    from fgbench.detector import get_detector
    from fgbench.parallel import run_parallel
    from fgbench.provenance import provenance
    from fgbench.results import results_dir, upsert_rows

    spec = get_task(task)
    spec.modality(modality)
    settings = list(dict.fromkeys(settings))
    for s in settings:
        if s not in SETTINGS:
            raise FgbenchError(f"restart setting {s!r} unknown; choose from {SETTINGS}")
    for d in detectors:
        get_detector(d)  # fail fast on an unknown name, before any rollout
    if not spec.disturbances:
        log(f"warning: task {task!r} declares no disturbances: every episode runs undisturbed")
    n_episodes = 2 * profile.test_rollouts if episodes is None else int(episodes)
    horizon = profile.horizon.get(task) or spec.horizon
    seeds = list(range(profile.detector_seeds)) if seeds is None else list(seeds)
    sets = collect_sets(task, modality, profile, workers=workers, include_test=False, policy_seed=policy_seed)
    out = results_dir() / profile.results_name / "restart.csv"
    prov = provenance()
    episode_seeds = [EPISODE_SEED_BASE[profile.split] + i for i in range(n_episodes)]
    # the episode logic is this module: editing it reruns the episodes instead of reusing stale ones
    protocol_code = cache.config_hash(Path(__file__).read_text())
    for detector in detectors:
        cls = get_detector(detector)
        config = profile.detector_config.get(detector, {})
        with_image = cls.traits(**config).consumes == "images"
        figure_record, headline = None, "paper" if "paper" in settings else settings[0]
        for seed in seeds:
            base = {"task": task, "modality": modality, "policy_seed": policy_seed, "demos_source": sets.demos_source,
                    "profile": profile.results_name,
                    "detector": detector, "seed": seed, "setting": "", "p_disturb": p, "max_restarts": max_restarts, "horizon": horizon,
                    "alpha": profile.alpha,
                    "episode_seeds": f"{episode_seeds[0]}-{episode_seeds[-1]}" if episode_seeds else "",
                    "detector_config": json.dumps(config, sort_keys=True),
                    "rollout_files": json.dumps(fit_inputs(sets.files))}
            reason = not_run_reason(detector, profile, sets)
            if reason is not None:
                log(f"{detector}: not run ({reason})")
                upsert_rows(out, [{**base, "setting": s, "pool": "all", "metric": "not_run", "value": float("nan"),
                                   "reason": reason, **prov} for s in settings], key=RESULT_KEY)
                break
            try:
                fitted = calibrated_detector(detector, seed, sets, profile, task, modality)
                det_path, tau = fitted.path, fitted.threshold
                if not math.isfinite(tau.value):
                    log(f"warning: {detector} seed {seed}: tau = {tau.value} ({tau.reason}); the monitor never fires")
                keys = {s: cache.artifact_path(
                    "restarts", f"{task}-{modality}-{detector}-s{seed}-{s}", cache.file_hash(det_path), protocol_code,
                    episode_seeds, p, max_restarts, horizon, spec.disturbances, *sim_key(), suffix=".json")
                    for s in settings}
                todo = [s for s in settings if force or cache.check(keys[s]) is not None]
                with cache.locks(keys[s] for s in todo):  # another run may be making them: wait, then look again
                    todo = [s for s in todo if cache.must_make(keys[s], force)]
                    if todo:
                        log(f"{task}/{modality}: restart {detector} seed {seed} ({', '.join(todo)}), "
                            f"{n_episodes} episodes")
                        jobs = [RestartJob(sets.policy_path, str(det_path), task, modality, es, tuple(todo), tau.value,
                                           horizon, p, max_restarts, with_image) for es in episode_seeds]
                        start = time.perf_counter()
                        results = run_parallel(restart_job, jobs, workers=workers,
                                               description=f"restart {task}/{modality}/{detector}")
                        wall = time.perf_counter() - start
                        for i, s in enumerate(todo):
                            record = {"task": task, "modality": modality, "detector": detector, "seed": seed,
                                      "setting": s, "tau": tau.value, "tau_reason": tau.reason, "wall_seconds": wall,
                                      "settings_run_together": list(todo), "episodes": [r[i] for r in results]}
                            cache.publish(keys[s], lambda tmp, text=json.dumps(record): tmp.write_text(text))
            except Exception as exc:  # noqa: BLE001 - a detector's own failure is its row, not the run's end
                log(f"error: {detector} seed {seed}: {one_line(exc)}")
                upsert_rows(out, [{**base, "setting": s, "pool": "all", "metric": ERROR_METRIC, "value": float("nan"),
                                   "reason": one_line(exc), **prov} for s in settings], key=RESULT_KEY)
                continue
            rows = []
            for s in settings:
                record = json.loads(keys[s].read_text())
                rows += restart_rows(record["episodes"], {**base, "setting": s, "detail": str(keys[s])}, tau,
                                     record["wall_seconds"], record.get("settings_run_together", ()))
            upsert_rows(out, [{**r, **prov} for r in rows], key=RESULT_KEY)
            if figure_record is None and policy_seed == 0:  # Figure 2: the first policy and seed, headline setting
                figure_record = json.loads(keys[headline].read_text())
        figure = results_dir() / profile.results_name / "figures" / f"restart_{task}_{modality}_{detector}.png"
        if figure_record is not None and plot_figure(figure_record, figure) is not None:
            log(f"figure: {figure}")
    return out


def plot_figure(record: dict, path: Path) -> Path | None:
    """Redraw the restart figure from a cached restart record (the JSON artifact)."""
    episode = pick_episode(record["episodes"])
    if episode is None:
        return None
    outcome = f"succeeded on attempt {episode['n_attempts']}" if episode["success"] else \
        f"failed after {episode['n_attempts']} attempt(s)"
    title = (f"{record['task']}/{record['modality']} {record['detector']} (seed {record['seed']}), "
             f"{record['setting']} setting: episode seed {episode['seed']} {outcome}")
    return plot_restart_episode(episode, float(record["tau"]), path, title)


def summary(path: Path, task: str, modality: str, policy_seed: int = 0):
    """Headline table for the CLI: per detector and setting, mean over seeds of the 'all' pool (of
    the cell's policy `policy_seed`)."""
    from fgbench.results import read_table

    df = read_table(path)
    metrics = ["success_rate_no_monitor", "success_rate_with_monitor", "improvement", "mean_attempts", "stop_rate",
               "false_stops", "wall_seconds"]
    df = df[(df.task == task) & (df.modality == modality) & (df.policy_seed == policy_seed) & (df["pool"] == "all")
            & df.metric.isin(metrics)]
    table = df.groupby(["detector", "setting", "metric"])["value"].mean().unstack("metric")
    return table[[m for m in metrics if m in table.columns]]


@register_protocol
class Restart(Protocol):
    name = "restart"
    result_key = RESULT_KEY
    order = 20

    def jobs(self, profile: Profile, detectors: list[str] | None = None, seeds: list[int] | None = None) -> list[Job]:
        # its own detectors and seeds (each seed runs its own episodes): the command line's --detector
        # choice is for detection and timing
        seeds = tuple(seeds or range(profile.restart_seeds))
        return [Job(self.name, t, m, tuple(profile.restart_detectors), seeds)
                for t, m in profile.cells(profile.restart_cells)]

    def run(self, job: Job, profile: Profile, workers: int | None = None, log=print, force: bool = False) -> Path:
        return run_restart(job.task, job.modality, list(job.detectors), profile, seeds=list(job.seeds),
                           workers=workers, log=log, force=force, policy_seed=job.policy_seed, **job.options)

    def summary(self, path: Path, job: Job):
        return (f"{job.title} restart (mean over seeds)  -> {path}\n"
                + summary(path, job.task, job.modality, job.policy_seed).round(3).to_string())

    def section(self, df, ref: dict, profile: str) -> list[str]:
        return _restart_section(df, ref, profile)


RESTART_METRICS = {"success_rate_no_monitor": "success, no monitor", "success_rate_with_monitor": "with monitor",
                   "improvement": "improvement", "mean_attempts": "mean attempts", "stop_rate": "stop rate",
                   "false_stop_rate": "false stops / stops", "wall_seconds": "wall s"}


def _restart_section(df, ref: dict, profile: str) -> list[str]:
    out = ["## Restart (the paper's Table 2)", "",
           "An alarm (score > τ) stops the attempt, the scene is reset and the policy starts again, at most twice. "
           "A false stop is a stopped attempt whose unstopped replay (same seed) succeeds. `paper`: a disturbance "
           "does not recur after a reset (the headline); `strict`: every attempt draws its own. Mean over detector "
           f"seeds{and_over_policies(df)}; every row in `results/{profile}/restart.csv`, figures in "
           f"`results/{profile}/figures/`.", ""]
    out += metric_table(df[df.pool == "all"], ["task", "modality", "detector", "setting"], RESTART_METRICS)
    paper = ref.get("restart", {})
    rows = [[t, m, f"{v['original']:.3f}", f"{v['with_restart']:.3f}"] for m, tasks in paper.items()
            for t, v in tasks.items()]
    out += ["The paper's Table 2 (FailGuard, image policies):", "",
            *table(["task", "modality", "success, no monitor", "with monitor"], rows), ""]
    return out
