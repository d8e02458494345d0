"""Rollout throughput: fgbench's rollout loop against bare robosuite env.step and raw mujoco.mj_step.

    rollout/<task>/policy        run_policy_episode (fgbench.rollout): seeded reset, policy.act,
                                 TaskEnv.step, recording; low_dim, no frames (as the profiles run it)
    rollout/<task>/bare_env      robosuite's env.step of the same environment (same controller, same
                                 control frequency), replaying the same episodes' actions open-loop;
                                 *_with_reset also counts the TaskEnv.reset of each episode, like the
                                 rollout figure (which is compared with it)
    rollout/<task>/mj_step       raw mujoco.mj_step of the same model, control_timestep/timestep
                                 substeps per control step from the same states: the physics limit
    rollout/<task>/reset_*       robosuite's hard reset (the model rebuilt from XML) against
                                 TaskEnv.reset (soft where that is exact: can; lift's is hard too)
    rollout/lift/workers_{1,2}   the same rollouts through fgbench.parallel.run_parallel with 1 worker
                                 (in this process) and 2 worker processes (fgbench's persistent pool,
                                 as `collect` uses it; its start-up is the separate worker_startup):
                                 scaling efficiency = throughput(2) / (2 x throughput(1))

Lift uses the smoke profile's trained policy; can (full runs only) an untrained policy of the
same architecture: the same compute per step, but its trajectories are not a trained policy's.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from benchutil import QUICK, measure_memory, set_figure, size

TASKS = ["lift"] if QUICK else ["lift", "can"]
N_ROLLOUTS = size(4, 2)
ROUNDS = size(3, 1)
N_PARALLEL = size(16, 4)
PARALLEL_ROUNDS = size(2, 1)


@pytest.fixture(scope="module")
def setups(smoke_policy, smoke_horizon, tmp_path_factory):
    """task -> (policy path, horizon, note)."""
    out = {"lift": (str(smoke_policy), smoke_horizon, "smoke profile's trained policy")}
    if "can" in TASKS:
        from fgbench.envs import EnvConfig, TaskEnv
        from fgbench.pipeline import policy_config
        from fgbench.policy import BCPolicy

        config = policy_config("can", "low_dim")
        with TaskEnv(EnvConfig("can")) as env:
            obs = env.reset(0)
        dims = {k: int(np.asarray(obs[k]).shape[-1]) for k in config.obs_keys}
        policy = BCPolicy(config, dims, {k: (np.zeros(d), np.ones(d)) for k, d in dims.items()}).eval()
        path = policy.save(tmp_path_factory.mktemp("policy") / "can-untrained.pt")
        out["can"] = (str(path), smoke_horizon, "untrained policy of the BC architecture (same compute per step)")
    return out


def _jobs(policy_path: str, task: str, horizon: int, n: int, seed0: int = 0):
    from fgbench.rollout import CollectConfig

    config = CollectConfig(task, "low_dim", "in_domain", n=n, seed=seed0, fixed_length=True, horizon=horizon,
                           record_frames=False)
    return [(policy_path, "bench", config, seed0 + i) for i in range(n)]


@pytest.fixture(scope="module")
def episodes(setups):
    """task -> the benchmark's episodes, run once (their actions and states drive the baselines)."""
    from fgbench.rollout import run_policy_episode

    return {task: [run_policy_episode(j) for j in _jobs(path, task, horizon, N_ROLLOUTS)]
            for task, (path, horizon, _) in setups.items()}


@pytest.mark.parametrize("task", TASKS)
def test_policy_rollout(benchmark, task, setups, episodes):
    from fgbench.rollout import run_policy_episode

    path, horizon, note = setups[task]
    jobs = _jobs(path, task, horizon, N_ROLLOUTS)
    with measure_memory(benchmark.extra_info):
        benchmark.pedantic(lambda: [run_policy_episode(j) for j in jobs], rounds=ROUNDS, iterations=1,
                           warmup_rounds=0)
    steps = N_ROLLOUTS * horizon
    set_figure(benchmark, id=f"rollout/{task}/policy", group="throughput", kind="rate", unit="steps/s", work=steps,
               baseline=[f"rollout/{task}/bare_env_with_reset", f"rollout/{task}/mj_step"],
               figure=f"{task} low_dim rollout (run_policy_episode, 1 process), {N_ROLLOUTS} x {horizon} steps, resets included",
               notes=[note])


@pytest.mark.parametrize("task", TASKS)
def test_bare_env_step(benchmark, task, setups, episodes):
    from fgbench.envs import EnvConfig, TaskEnv

    path, horizon, note = setups[task]
    eps = episodes[task]
    env = TaskEnv(EnvConfig(task))
    raw = env.env

    def replay():
        for ep in eps:  # resets untimed: this is env.step alone
            env.reset(int(ep.attrs["seed"]))
            start = time.perf_counter()
            for a in ep.actions:
                raw.step(a)
            replay.seconds += time.perf_counter() - start

    replay.seconds = 0.0
    with measure_memory(benchmark.extra_info):
        benchmark.pedantic(replay, rounds=ROUNDS, iterations=1)
    env.close()
    steps = sum(len(ep.actions) for ep in eps)
    rate = steps * ROUNDS / replay.seconds
    set_figure(benchmark, id=f"rollout/{task}/bare_env_with_reset", group="throughput", kind="rate",
               unit="steps/s", work=steps,
               figure=f"{task} robosuite env.step replaying the rollouts' actions, TaskEnv.reset included",
               notes=[note, "same controller (BASIC/OSC_POSE), 20 Hz, no cameras"],
               figures=[dict(id=f"rollout/{task}/bare_env", group="throughput", kind="rate", unit="steps/s", value=rate,
                             baseline=f"rollout/{task}/mj_step",
                             figure=f"{task} bare robosuite env.step (same env and actions, resets excluded)")])


@pytest.mark.parametrize("task", TASKS)
def test_raw_mj_step(benchmark, task, setups, episodes):
    import mujoco

    from fgbench.envs import EnvConfig, TaskEnv

    eps = episodes[task]
    env = TaskEnv(EnvConfig(task))
    raw = env.env
    model, data = raw.sim.model._model, raw.sim.data._data
    substeps = int(round(raw.control_timestep / raw.model_timestep))
    # the physical states the env passed through, and the torques its controller applied there
    states = []
    for ep in eps:
        env.reset(int(ep.attrs["seed"]))
        for a in ep.actions:
            q, v, act = data.qpos.copy(), data.qvel.copy(), data.act.copy()
            raw.step(a)
            states.append((q, v, act, data.ctrl.copy()))

    def physics():
        for q, v, act, ctrl in states:
            data.qpos[:], data.qvel[:], data.ctrl[:] = q, v, ctrl
            if len(act):
                data.act[:] = act
            for _ in range(substeps):
                mujoco.mj_step(model, data)

    benchmark.pedantic(physics, rounds=ROUNDS, iterations=1)
    env.close()
    set_figure(benchmark, id=f"rollout/{task}/mj_step", group="throughput", kind="rate", unit="steps/s",
               work=len(states),
               figure=f"{task} raw mujoco.mj_step x {substeps} per control step (physics limit), same model and states",
               notes=["torques held for the control step (robosuite's controller recomputes them every substep)"])


@pytest.mark.parametrize("task", TASKS)
def test_reset(benchmark, task):
    from fgbench.envs import EnvConfig, TaskEnv

    n = size(5, 3)
    with TaskEnv(EnvConfig(task)) as hard, TaskEnv(EnvConfig(task)) as soft:
        hard.soft_resets = False
        seeds = iter(range(10**6))
        start = time.perf_counter()
        for _ in range(n):
            soft.reset(next(seeds))
        soft_s = (time.perf_counter() - start) / n
        benchmark.pedantic(lambda: hard.reset(next(seeds)), rounds=n, iterations=1, warmup_rounds=1)
    set_figure(benchmark, id=f"rollout/{task}/reset_hard", group="throughput", kind="time", unit="ms",
               baseline=f"rollout/{task}/reset_soft",
               figure=f"{task} hard reset (robosuite hard_reset=True: model rebuilt from XML every episode)",
               figures=[dict(id=f"rollout/{task}/reset_soft", group="throughput", kind="time", unit="ms",
                             value=soft_s * 1e3,
                             figure=f"{task} TaskEnv.reset (soft where exact; here "
                                    f"{'soft' if soft.reset_reason is None else 'hard: a model per seed'})")])


@pytest.mark.parametrize("workers", [1, 2])
def test_parallel_rollouts(benchmark, workers, setups):
    from fgbench.parallel import run_parallel

    path, horizon, note = setups["lift"]
    jobs = _jobs(path, "lift", horizon, N_PARALLEL, seed0=100)
    from benchutil import episode_with_peak_rss

    results, walls = {}, []

    def run():
        start = time.perf_counter()
        results["out"] = run_parallel(episode_with_peak_rss, jobs, workers=workers, description=f"{workers} worker(s)")
        walls.append(time.perf_counter() - start)

    with measure_memory(benchmark.extra_info):
        # the first round starts the (persistent) pool's workers: kept out of the throughput, reported
        # as start-up below
        benchmark.pedantic(run, rounds=PARALLEL_ROUNDS, iterations=1, warmup_rounds=1)
    eps = [ep for ep, _ in results["out"]]
    steps = sum(len(ep.actions) for ep in eps)
    in_episode = steps / sum(ep.attrs["seconds"] for ep in eps)  # per worker, without start-up
    info = dict(id=f"rollout/lift/workers_{workers}", group="throughput", kind="rate", unit="steps/s", work=steps,
                figure=f"lift rollouts through run_parallel, {workers} worker(s), {N_PARALLEL} x {horizon} steps (wall)",
                notes=[note], worker_peak_rss_mb=round(max(p for _, p in results["out"]), 1))
    per_worker = dict(id=f"rollout/lift/workers_{workers}_per_worker", group="throughput", kind="rate", unit="steps/s",
                      value=in_episode, figure=f"lift per-worker steps/s inside episodes, {workers} worker(s)")
    figures = [per_worker]
    if workers == 2:
        info.update(baseline="rollout/lift/workers_1", baseline_scale=2.0,
                    notes=[note, "ratio = scaling efficiency of a started pool (start-up: worker_startup)"])
        per_worker.update(baseline="rollout/lift/workers_1_per_worker",
                          notes=["ratio < 1: the two workers slow each other down (2 cores, shared caches, other load)"])
        figures.append(dict(id="rollout/lift/worker_startup", group="throughput", kind="time", unit="s",
                            value=max(0.0, walls[0] - min(walls[1:])),
                            figure="start-up of a 2-worker pool (first round's wall time over a started pool's)",
                            notes=["spawn, imports, policy load, env build"]))
    else:
        info["notes"] = [note, "in this process, env already built"]
    set_figure(benchmark, figures=figures, **info)
