"""How fast the fast control step could be while robosuite still computes what #22 leaves to it.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/fast_step_floor.py [task ...]

Per task, on one seeded trajectory of small random actions (the benchmark's, benchmarks/
test_control_step.py), medians over interleaved rounds of 100 steps, per control step:
`reference` robosuite's env.step, `fast` fgbench's, `physics` MuJoCo's mj_step1 + mj_step2 for
every substep (what the fast step runs besides the control law), and `robosuite_kept` what
robosuite computes once per control step on either path: every enabled observable's sensor, the
reward and success check (`reward()`), and `_get_observations()`. `floor` = physics +
robosuite_kept: no control law at all. `best_ratio` = reference / floor is the most any fast step
could reach with robosuite's observables, reward and success left as they are.
"""

from __future__ import annotations

import sys
import time

import mujoco
import numpy as np

from fgbench.envs import EnvConfig, TaskEnv

STEPS, ROUNDS = 100, 7


def per_step_ms(fn, env: TaskEnv, actions: np.ndarray) -> float:
    env.reset(0)
    start = time.perf_counter()
    fn(env, actions)
    return (time.perf_counter() - start) / len(actions) * 1e3


def steps(env: TaskEnv, actions: np.ndarray) -> None:
    for a in actions:
        env.step(a)


def physics(env: TaskEnv, actions: np.ndarray) -> None:
    m, d = env.env.sim.model._model, env.env.sim.data._data
    for _ in range(len(actions) * int(env.env.control_timestep / env.env.model_timestep)):
        mujoco.mj_step1(m, d)
        mujoco.mj_step2(m, d)


def kept(env: TaskEnv, actions: np.ndarray) -> None:
    e = env.env
    sensors = [o._sensor for o in e._observables.values() if o._enabled]
    for a in actions:
        for sensor in sensors:
            sensor(e._obs_cache)
        e.reward(a)
        e._get_observations()


def main(tasks: list[str]) -> None:
    print("task       reference  fast   physics  robosuite_kept  floor  fast_x  best_ratio  (ms per control step)")
    for task in tasks:
        envs = {"reference": TaskEnv(EnvConfig(task, sim="reference")), "fast": TaskEnv(EnvConfig(task, sim="fast"))}
        actions = np.random.default_rng(0).uniform(-0.3, 0.3, (STEPS, envs["fast"].action_dim))
        paths = {"reference": (steps, envs["reference"]), "fast": (steps, envs["fast"]),
                 "physics": (physics, envs["fast"]), "robosuite_kept": (kept, envs["fast"])}
        for fn, env in paths.values():  # numba compiled, caches warm
            per_step_ms(fn, env, actions[:20])
        ms = {p: [] for p in paths}
        for _ in range(ROUNDS):
            for p, (fn, env) in paths.items():
                ms[p].append(per_step_ms(fn, env, actions))
        m = {p: float(np.median(v)) for p, v in ms.items()}
        floor = m["physics"] + m["robosuite_kept"]
        print(f"{task:10s} {m['reference']:9.3f} {m['fast']:6.3f} {m['physics']:8.3f} {m['robosuite_kept']:15.3f} "
              f"{floor:6.3f} {m['reference'] / m['fast']:7.2f} {m['reference'] / floor:11.2f}")
        for env in envs.values():
            env.close()


if __name__ == "__main__":
    main(sys.argv[1:] or ["lift", "can", "square", "tool_hang", "transport"])
