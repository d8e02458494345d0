"""Demonstrations from the scripted experts, written as robomimic-layout HDF5.

Episodes are seeded (seed = index of the attempt); only successes are kept, and each demo ends
`post_success_steps` after its first success: a few (5), as robomimic's do, unless the task file
asks for more. Rollouts run to a fixed horizon, so a policy whose demos stop right after success
has never seen what to do next; a task whose expert then holds still (lift) records that hold.
The file records how many attempts it took, so the expert's success rate travels with its data.

Attempts run in seed order, in chunks whose outcomes are kept in the cache (`attempts_dir`) until
the demos file is written: a killed run resumes where it stopped, and a run that ran out of
attempts keeps them for a rerun with a smaller `--n`. The demos are the first `n` successes in
seed order, so a resumed run writes the same file as an uninterrupted one.

Noise injection (DART, Laskey et al. 2017), `DemoConfig.action_noise`: the arm receives the
expert's action plus seeded Gaussian noise on its pose dims (the gripper dim is left alone), while
the demo records the expert's clean action, so the demos visit states slightly off the expert's
path and label them with the expert's correction. The default `None` means the task's own default
(`[demos] action_noise` in its task file, 0 when absent).

Gripper delay, `DemoConfig.gripper_delay` (the same idea for the gripper dim): each change of the
expert's gripper command reaches the fingers a seeded 0..gripper_delay steps late, while the demo
records the command on time. A scripted expert closes at one crisp state, so without it each demo
holds a single "fingers open, at the grasp, close now" step, and BC policies stall there with
open fingers; the delay adds a few such steps per demo, all labelled with the expert's command.
"""

from __future__ import annotations

import pickle
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from fgbench import cache
from fgbench.envs import EnvConfig, TaskEnv, render_key
from fgbench.errors import FgbenchError
from fgbench.experts import get_expert
from fgbench.hdf5io import Episode, read_dataset, write_dataset
from fgbench.parallel import run_parallel
from fgbench.sim import default_sim
from fgbench.taskspec import get_task

POST_SUCCESS_STEPS = 5
DEMO_SEED_OFFSET = 1_000_000  # demo seeds never coincide with rollout seeds
ATTEMPT_CHUNK = 50  # expert attempts between two checkpoints of their outcomes


@dataclass(frozen=True)
class DemoConfig:
    task: str
    modality: str = "low_dim"
    n: int = 50
    variant: str = "in_domain"
    # give up after n * factor attempts; None = the task file's `[demos] max_attempts_factor`, else 3
    max_attempts_factor: int | None = None
    valid_fraction: float = 0.1
    split_seed: int = 0
    # std of the Gaussian noise added to the executed arm-pose action dims (the recorded action stays
    # the expert's); None = the task file's `[demos] action_noise`, else 0
    action_noise: float | None = None
    # steps recorded after the first success; None = the task file's `[demos] post_success_steps`,
    # else POST_SUCCESS_STEPS
    post_success_steps: int | None = None
    # most steps a gripper command change is executed late (the recorded action stays on time);
    # None = the task file's `[demos] gripper_delay`, else 0
    gripper_delay: int | None = None
    sim: str = field(default_factory=default_sim)  # control-step path: "fast" or "reference" (fgbench.envs)

    @property
    def env_config(self) -> EnvConfig:
        return EnvConfig(self.task, self.variant, self.modality, sim=self.sim)

    def resolved(self) -> "DemoConfig":
        """The same config with `action_noise`, `gripper_delay`, `post_success_steps` and
        `max_attempts_factor` taken from the task file where they are None."""
        task_demos = get_task(self.task).demos
        if self.max_attempts_factor is None:
            self = replace(self, max_attempts_factor=int(task_demos.get("max_attempts_factor", 3)))
        if self.action_noise is None:
            self = replace(self, action_noise=float(task_demos.get("action_noise", 0.0)))
        if self.gripper_delay is None:
            self = replace(self, gripper_delay=int(task_demos.get("gripper_delay", 0)))
        if self.post_success_steps is None:
            self = replace(self, post_success_steps=int(task_demos.get("post_success_steps", POST_SUCCESS_STEPS)))
        return self

    def hashed(self) -> dict:
        """What the cache key and the file record: the resolved config, with fields added after the
        first cached demos left out while they hold their no-op value (so those demos keep their keys)."""
        d = asdict(self.resolved())
        for name, noop in _ADDED_FIELDS.items():
            if d[name] == noop:
                del d[name]
        return d


# Fields added to DemoConfig after demos were first cached, with their no-op values.
_ADDED_FIELDS = {"action_noise": 0.0, "post_success_steps": POST_SUCCESS_STEPS, "gripper_delay": 0, "sim": "reference"}

# The gripper dim of each 7-d OSC_POSE arm action gets no noise (a flicker of the fingers would
# drop the object rather than teach a recovery).
ARM_DIMS = 7


def noise_mask(action_dim: int) -> np.ndarray:
    """True for the pose dims (per arm: 3 position, 3 rotation), False for each arm's gripper dim."""
    return np.arange(action_dim) % ARM_DIMS != ARM_DIMS - 1


class GripperDelay:
    """Executes each change of the gripper commands `dims` a seeded 0..max_steps steps late."""

    def __init__(self, dims: np.ndarray, max_steps: int, rng: np.random.Generator):
        self.dims, self.max_steps, self.rng = dims, max_steps, rng
        self.executed: np.ndarray | None = None  # the command the fingers are getting
        self.wait = np.full(len(dims), -1)  # steps left before a pending change; -1 = none pending

    def __call__(self, action: np.ndarray, executed: np.ndarray) -> np.ndarray:
        command = action[self.dims]
        if self.executed is None:
            self.executed = command.copy()
        for i in range(len(self.dims)):
            if np.sign(command[i]) == np.sign(self.executed[i]):
                self.wait[i] = -1  # nothing to change (or the expert changed its mind)
                self.executed[i] = command[i]
                continue
            if self.wait[i] < 0:
                self.wait[i] = self.rng.integers(0, self.max_steps + 1)
            if self.wait[i] == 0:
                self.executed[i], self.wait[i] = command[i], -1
            else:
                self.wait[i] -= 1
        out = executed.copy()
        out[self.dims] = self.executed
        return out


_ENVS: dict[EnvConfig, TaskEnv] = {}


def _worker_env(config: EnvConfig) -> TaskEnv:
    if config not in _ENVS:
        _ENVS[config] = TaskEnv(config)
    return _ENVS[config]


def run_expert_episode(job: tuple) -> tuple[int, Episode | None, float]:
    """One seeded expert episode, job = (env config, seed[, action noise std[, post-success steps
    [, gripper delay]]]); returns (seed, episode if it succeeded else None, seconds). With noise or
    delay, the executed action is the expert's plus seeded Gaussian noise on the pose dims, with
    gripper changes late, and the recorded action is the expert's own."""
    config, seed, *rest = job
    noise = float(rest[0]) if rest else 0.0
    post_success_steps = int(rest[1]) if len(rest) > 1 else POST_SUCCESS_STEPS
    gripper_delay = int(rest[2]) if len(rest) > 2 else 0
    start = time.perf_counter()
    env = _worker_env(config)
    obs = env.reset(seed)
    expert = get_expert(config.task)(env.env)
    noise_rng = np.random.default_rng([seed, 2])  # independent of the env's rng and the rollouts' noise
    mask = noise_mask(env.action_dim)
    delay = GripperDelay(np.flatnonzero(~mask), gripper_delay, np.random.default_rng([seed, 3])) \
        if gripper_delay > 0 else None
    keys = list(obs)
    record = {k: [] for k in keys}
    actions, rewards, states, nexts = [], [], [], {k: [] for k in keys}
    first_success = None
    for t in range(env.spec.horizon):
        states.append(env.get_state())
        for k in keys:
            record[k].append(obs[k])
        action = np.clip(expert(env.raw_obs), -1.0, 1.0)
        executed = action
        if noise > 0:
            executed = np.clip(action + mask * noise_rng.normal(0.0, noise, action.shape), -1.0, 1.0)
        if delay is not None:
            executed = delay(action, executed)
        obs, reward, success = env.step(executed)
        for k in keys:
            nexts[k].append(obs[k])
        actions.append(action)
        rewards.append(reward)
        if success and first_success is None:
            first_success = t
        if first_success is not None and t >= first_success + post_success_steps:
            break
    seconds = time.perf_counter() - start
    if first_success is None:
        return seed, None, seconds
    n = len(actions)
    dones = np.zeros(n, dtype=np.int64)
    dones[-1] = 1
    episode = Episode(
        obs={k: np.stack(v) for k, v in record.items()},
        next_obs={k: np.stack(v) for k, v in nexts.items()},
        actions=np.stack(actions).astype(np.float64),
        rewards=np.array(rewards),
        dones=dones,
        states=np.stack(states),
        attrs={"seed": seed, "first_success_step": first_success},
    )
    return seed, episode, seconds


def demo_path(config: DemoConfig) -> Path:
    renders = render_key(config.env_config)
    return cache.artifact_path("demos", f"{config.task}-{config.modality}", config.hashed(),
                               _expert_version(config.task), *renders)


def _expert_version(task: str) -> str:
    """The expert's source and the shared servo code, so that editing either invalidates cached demos."""
    import inspect

    from fgbench.experts import base

    return cache.config_hash(inspect.getsource(inspect.getmodule(get_expert(task))), inspect.getsource(base))


def generate_demos(config: DemoConfig, workers: int | None = None, out: Path | None = None,
                   force: bool = False) -> tuple[Path, dict]:
    """Collect `config.n` successful expert demos; returns (path, stats)."""
    spec = get_task(config.task)
    spec.variant(config.variant)
    spec.modality(config.modality)
    get_expert(config.task)  # clear error if the task has no expert
    config = config.resolved()
    path = Path(out) if out else demo_path(config)
    cache.ensure(path, lambda tmp: _make_demos(config, tmp, workers, force), force=force)
    return path, {**read_stats(path), **cache.measured(path, "expert", {})}


def _make_demos(config: DemoConfig, path: Path, workers: int | None, force: bool) -> dict:
    """Write `config`'s demos file at `path` (under the demos' cache lock); returns what it measured."""
    env_config = config.env_config
    store = attempts_dir(config)
    if force:
        shutil.rmtree(store, ignore_errors=True)
    done = _load_attempts(store)  # (seed, episode or None, seconds), seeds consecutive from the offset
    max_attempts = config.n * config.max_attempts_factor

    def n_successes() -> int:
        return sum(ep is not None for _, ep, _ in done)

    while n_successes() < config.n and len(done) < max_attempts:
        # attempt a chunk sized by the success rate so far
        rate = n_successes() / len(done) if done else 1.0
        chunk = min(max_attempts - len(done), ATTEMPT_CHUNK,
                    max(2, int(np.ceil((config.n - n_successes()) / max(rate, 0.2)))))
        first = DEMO_SEED_OFFSET + len(done)
        jobs = [(env_config, s, config.action_noise, config.post_success_steps, config.gripper_delay)
                for s in range(first, first + chunk)]
        results = run_parallel(run_expert_episode, jobs, workers=workers,
                               description=f"demos {config.task}/{config.modality} ({n_successes()}/{config.n} kept)")
        with cache.atomic_path(store / f"seeds-{first:09d}-{first + chunk - 1:09d}.pkl") as tmp:
            tmp.write_bytes(pickle.dumps(results))
        done += results
    # the first n successes; the attempts (and seconds) it took to reach the n-th of them
    kept: list[Episode] = []
    attempts, seconds = 0, 0.0
    for _, episode, sec in done:
        if len(kept) == config.n:
            break
        attempts += 1
        seconds += sec
        if episode is not None:
            kept.append(episode)
    if len(kept) < config.n:
        raise FgbenchError(
            f"the {config.task} expert succeeded in only {len(kept)} of {attempts} attempts; "
            f"{config.n} demos needed (ask for fewer with --n: the attempts are kept in {store} and reused; "
            "or allow more with the task file's [demos] max_attempts_factor, or improve the expert)")
    rng = np.random.default_rng(config.split_seed)
    order = rng.permutation(len(kept))
    n_valid = max(1, int(round(config.valid_fraction * len(kept)))) if len(kept) > 1 else 0
    masks = {"valid": sorted(order[:n_valid].tolist()), "train": sorted(order[n_valid:].tolist())}
    with TaskEnv(env_config) as env:
        env_args = env.env_args()
    stats = {"expert_attempts": attempts, "expert_successes": len(kept)}
    write_dataset(path, kept, env_args, masks=masks, attrs={**stats, "config": config.hashed()})
    shutil.rmtree(store, ignore_errors=True)  # the demos file holds what is needed now
    # wall-clock time goes in the entry's record, not the file: the same demos are then the same bytes
    return {"expert": {"expert_seconds": round(seconds, 2)}}


def attempts_dir(config: DemoConfig) -> Path:
    """Where the outcomes of a demo config's expert attempts wait for its demos file: keyed by what
    decides an attempt (task, variant, modality, noise, post-success steps, the expert's code), not
    by how many demos are wanted, so any `n` reuses them."""
    c = config.resolved()
    decides = {k: getattr(c, k) for k in ("task", "variant", "modality", "action_noise", "post_success_steps")}
    for name in ("gripper_delay", "sim"):  # absent at their no-op value: older attempts keep their key
        if getattr(c, name) != _ADDED_FIELDS[name]:
            decides[name] = getattr(c, name)
    return cache.artifact_path("demos", f"{c.task}-{c.modality}-attempts", decides, _expert_version(c.task),
                               *render_key(c.env_config), suffix="")


def _load_attempts(store: Path) -> list[tuple[int, Episode | None, float]]:
    """The attempts checkpointed in `store`, in seed order, up to the first missing chunk (a chunk
    whose write was interrupted is simply attempted again)."""
    done: list = []
    for chunk in sorted(store.glob("seeds-*.pkl")):  # zero-padded seeds: name order = seed order
        first = int(chunk.stem.split("-")[1])
        if first != DEMO_SEED_OFFSET + len(done):
            break
        try:
            done += pickle.loads(chunk.read_bytes())  # our own cache artifact
        except Exception:  # unreadable (disk trouble): redo it and everything after it
            break
    return done


def read_stats(path: Path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        return {k: int(f["data"].attrs[k]) for k in ("expert_attempts", "expert_successes") if k in f["data"].attrs}


def load_demos(path: Path, obs_keys: list[str], split: str | None = None) -> list[Episode]:
    return read_dataset(path, obs_keys=obs_keys, filter_key=split)


def add_privileged_obs(task: str, episodes: list[Episode], keys: tuple[str, ...]) -> None:
    """Give each episode the low-dim obs `keys` it lacks, recomputed from its recorded MuJoCo
    `states` in a low-dim env of the task (our image demos store images and proprioception only;
    robomimic's image files have the low-dim keys too, and keys an episode has are left alone)."""
    low_dim_keys = get_task(task).modality("low_dim").obs_keys
    unknown = sorted(set(keys) - set(low_dim_keys))
    if unknown:
        raise FgbenchError(f"{unknown} are not low-dim obs keys of {task} (those are {list(low_dim_keys)})")
    todo = [ep for ep in episodes if any(k not in ep.obs for k in keys)]
    if not todo:
        return
    with TaskEnv(EnvConfig(task, "in_domain", "low_dim")) as env:
        env.reset(0)  # builds the model; each state below overwrites the sim's state completely
        for ep in todo:
            rows = []
            for state in ep.states:
                env.env.sim.set_state_from_flattened(state)
                rows.append(env.refresh())
            for k in keys:
                if k not in ep.obs:
                    ep.obs[k] = np.stack([r[k] for r in rows])


def evaluate_expert(task: str, n: int = 50, workers: int | None = None) -> dict:
    """Success rate of the task's expert over exactly `n` seeded in-domain episodes -> results/experts.csv."""
    from fgbench.provenance import provenance
    from fgbench.results import results_dir, upsert_rows

    config = EnvConfig(task, "in_domain", "low_dim")
    get_expert(task)
    jobs = [(config, DEMO_SEED_OFFSET + i) for i in range(n)]
    results = run_parallel(run_expert_episode, jobs, workers=workers, description=f"expert {task}")
    successes = [ep for _, ep, _ in results if ep is not None]
    row = {
        "task": task, "episodes": n, "successes": len(successes), "success_rate": round(len(successes) / n, 4),
        "seeds": f"{DEMO_SEED_OFFSET}-{DEMO_SEED_OFFSET + n - 1}",
        "mean_first_success_step": round(float(np.mean([ep.attrs["first_success_step"] for ep in successes])), 1)
        if successes else float("nan"),
        "seconds_per_episode": round(float(np.mean([s for _, _, s in results])), 2),
        "expert_version": _expert_version(task),
        **provenance(),
    }
    upsert_rows(results_dir() / "experts.csv", [row], key=["task"])
    return row
