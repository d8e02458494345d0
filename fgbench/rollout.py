"""Roll a policy out and record what detectors consume, as robomimic-layout HDF5.

Per step: the policy's observations, features f_t = [h_t, a_t] (float32), action, reward, MuJoCo
state, success-so-far, the detector camera's frame and, from a chunked policy, the chunk it
predicted (`action_chunks`, with the `gripper_dims` attribute). Per rollout: final success, time
of first success, variant, seed and the policy checkpoint's hash.

By default a rollout runs to the task horizon even after success (`fixed_length`), so successes
and failures are equally long and episode length carries no label information.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fgbench import cache
from fgbench.envs import EnvConfig, TaskEnv, env_args, render_key
from fgbench.errors import FgbenchError
from fgbench.episode import run_steps
from fgbench.hdf5io import Episode, read_dataset, write_dataset
from fgbench.parallel import run_parallel
from fgbench.policy import BCPolicy, load_policy
from fgbench.sim import default_sim
from fgbench.taskspec import get_task


@dataclass(frozen=True)
class CollectConfig:
    task: str
    modality: str = "low_dim"
    variant: str = "in_domain"
    n: int = 50
    seed: int = 0  # rollout i uses seed + i
    fixed_length: bool = True  # keep running to the horizon after success
    post_success_steps: int = 10  # when not fixed_length: steps kept after the first success
    horizon: int | None = None  # default: the task's
    record_frames: bool = True  # detector-camera frames, also for low_dim policies
    disturbance: str | None = None  # a disturbance of the task file, applied on top of the variant
    sim: str = field(default_factory=default_sim)  # control-step path: "fast" or "reference" (fgbench.envs)

    @property
    def condition(self) -> str:
        return self.variant + (f"+{self.disturbance}" if self.disturbance else "")

    @property
    def env_config(self) -> EnvConfig:
        return EnvConfig(self.task, self.variant, self.modality, record_frames=self.record_frames, sim=self.sim)

    def hashed(self) -> dict:
        """What the cache key holds: every field, but `sim` only off robosuite's own path, so
        rollouts collected before the fast path existed keep their keys."""
        d = asdict(self)
        if d["sim"] == "reference":
            del d["sim"]
        return d


_WORKER: dict = {}


def worker_state(policy_path: str, env_config: EnvConfig) -> tuple[BCPolicy, TaskEnv]:
    """The policy and environment of this (worker) process, loaded once and kept between episodes."""
    st = os.stat(policy_path)
    key = (policy_path, st.st_size, st.st_mtime_ns)  # workers outlive a call: a retrained file is reloaded
    if _WORKER.get("policy_key") != key:
        _WORKER["policy"] = load_policy(policy_path)
        _WORKER["policy_key"] = key
    if _WORKER.get("env_config") != env_config:
        if "env" in _WORKER:
            _WORKER["env"].close()
        _WORKER["env"] = TaskEnv(env_config)
        _WORKER["env_config"] = env_config
    return _WORKER["policy"], _WORKER["env"]


def run_policy_episode(job: tuple[str, str, CollectConfig, int]) -> Episode:
    policy_path, policy_hash, config, seed = job
    policy, env = worker_state(policy_path, config.env_config)
    horizon = config.horizon or env.spec.horizon
    start = time.perf_counter()
    obs = env.reset(seed)
    disturbance = env.spec.disturbance(config.disturbance) if config.disturbance else None
    keys = list(policy.config.obs_keys) + list(policy.config.image_keys)
    record = {k: [] for k in keys}
    frames, feats, chunks, actions, rewards, states, succ = [], [], [], [], [], [], []
    first_success = None

    def record_step(t, obs, action, h):
        states.append(env.get_state())
        for k in keys:
            record[k].append(obs[k])
        if config.record_frames:
            frames.append(env.frame())
        feats.append(np.concatenate([h, action]).astype(np.float32))  # the policy's own action
        if policy.last_chunk is not None:
            chunks.append(policy.last_chunk.astype(np.float32))

    def record_outcome(t, executed, reward, success):
        nonlocal first_success
        actions.append(executed)
        rewards.append(reward)
        if success and first_success is None:
            first_success = t
        succ.append(first_success is not None)
        return not config.fixed_length and first_success is not None and t >= first_success + config.post_success_steps

    run_steps(env, policy, obs, disturbance, seed, horizon, before_action=record_step, after_step=record_outcome)
    n = len(actions)
    dones = np.zeros(n, dtype=np.int64)
    dones[-1] = 1
    extra = {"features": np.stack(feats), "success": np.array(succ)}
    if config.record_frames:
        extra["frames"] = np.stack(frames)
    if chunks:  # only chunked policies: every other rollout file keeps its bytes
        extra["action_chunks"] = np.stack(chunks)
    chunk_attrs = {"gripper_dims": np.array(env.gripper_dims, dtype=np.int64)} if chunks else {}
    return Episode(
        obs={k: np.stack(v) for k, v in record.items()},
        actions=np.stack(actions),
        rewards=np.array(rewards),
        dones=dones,
        states=np.stack(states),
        extra=extra,
        attrs={
            "success": first_success is not None,
            "first_success_step": -1 if first_success is None else first_success,
            "task": config.task,
            "variant": config.variant,
            "modality": config.modality,
            "condition": config.condition,
            "disturbance": config.disturbance or "",
            "disturbance_start": disturbance.start if disturbance else -1,
            "action_dim": env.action_dim,
            "seed": seed,
            "policy_hash": policy_hash,
            "sim": env.sim_path,  # the path taken: "reference" where the fast step does not apply
            "seconds": time.perf_counter() - start,
            **chunk_attrs,
        },
    )


def rollout_path(policy_path: Path, config: CollectConfig) -> Path:
    return rollout_key(config, cache.file_hash(policy_path))


def rollout_key(config: CollectConfig, policy_hash: str) -> Path:
    """Where the rollouts of `config` by the policy whose file hash is `policy_hash` are cached."""
    name = f"{config.task}-{config.modality}-{config.condition}"
    return cache.artifact_path("rollouts", name, config.hashed(), policy_hash, *render_key(config.env_config))


def collect(policy_path: str | Path, config: CollectConfig, workers: int | None = None, out: Path | None = None,
            force: bool = False) -> Path:
    """Collect `config.n` seeded rollouts of a policy (cached by policy hash and config)."""
    spec = get_task(config.task)
    spec.variant(config.variant)
    spec.modality(config.modality)
    if config.disturbance:
        spec.disturbance(config.disturbance)
    policy_path = Path(policy_path)
    policy = load_policy(policy_path)
    if policy.config.task != config.task or policy.config.modality != config.modality:
        raise FgbenchError(f"{policy_path} is a {policy.config.task}/{policy.config.modality} policy, "
                           f"not {config.task}/{config.modality}")
    path = Path(out) if out else rollout_path(policy_path, config)

    def make(tmp: Path) -> dict:
        from fgbench.bundle import NO_SIM, no_simulator

        if no_simulator():
            raise FgbenchError(f"the rollouts of {config.task}/{config.modality}/{config.condition} ({path.name}) are "
                               f"not in the cache, and {NO_SIM}=1 (a run on a bundle) forbids simulating them: the "
                               "bundle was made with another profile or policy; run without --bundle to collect them")
        phash = cache.file_hash(policy_path)
        jobs = [(str(policy_path), phash, config, config.seed + i) for i in range(config.n)]
        seeds = f"seeds {config.seed}-{config.seed + config.n - 1}"
        episodes = run_parallel(run_policy_episode, jobs, workers=workers,
                                description=f"rollouts {config.task}/{config.modality}/{config.condition} {seeds}",
                                rate=lambda ep: f"{len(ep) / ep.attrs['seconds']:.0f} steps/s")
        # wall-clock seconds go in the entry's record, not the file: the same rollouts are the same bytes
        seconds = [round(float(ep.attrs.pop("seconds")), 4) for ep in episodes]
        n_success = sum(bool(ep.attrs["success"]) for ep in episodes)
        write_dataset(tmp, episodes, env_args(config.env_config),
                      # the policy's file name, not its path: the same rollouts from another checkout are the same bytes
                      attrs={"config": asdict(config), "policy_hash": phash, "successes": n_success,
                             "policy_file": policy_path.name},
                      link_frames_to=f"{spec.frame_camera}_image")
        return {"episode_seconds": seconds}

    return cache.ensure(path, make, force=force)


def episode_seconds(path: str | Path) -> list[float]:
    """Wall-clock seconds of each rollout in a rollout file (from its cache record; files written
    before records existed kept them in each episode's attributes)."""
    recorded = cache.measured(path, "episode_seconds")
    if recorded is not None:
        return list(recorded)
    return [float(ep.attrs.get("seconds", float("nan"))) for ep in read_dataset(path)]
