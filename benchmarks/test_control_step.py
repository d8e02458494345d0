"""One control step per task on three paths, side by side in one run: robosuite's own `env.step`
(`--sim reference`), fgbench's compiled control step (`--sim fast`, fgbench.fastcontrol), and raw
physics (`mujoco.mj_step` x the substeps of a control step, no controller at all: the floor).

Each round runs the three paths one after the other (interleaved: this machine's speed drifts by
tens of percent between minutes, which would otherwise land on one path); each resets the
environment to one seeded state (not timed) and steps a fixed sequence of small random actions,
the same on every path, so the paths follow the same trajectory. The figures are the medians over
rounds per path. Low-dim observations, one thread. Target: fast >= 3x robosuite's env.step.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest
from benchutil import set_figure, size

TASKS = ["lift", "can", "square", "tool_hang", "transport"]
PATHS = ["reference", "fast", "physics"]
STEPS = size(100, 25)
ROUNDS = size(7, 2)


@pytest.mark.parametrize("task", TASKS)
def test_control_step(benchmark, task):
    from fgbench.envs import EnvConfig, TaskEnv

    # this task's two environments only: with every task's alive, the later tasks ran up to 1.5x
    # slower on the fast path (measured; more live objects for Python's collector to traverse)
    envs = {sim: TaskEnv(EnvConfig(task, sim=sim)) for sim in ("reference", "fast")}
    envs["physics"] = envs["reference"]
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (STEPS, envs["fast"].action_dim))
    substeps = int(envs["fast"].env.control_timestep / envs["fast"].env.model_timestep)

    def run(path: str) -> None:
        env = envs[path]
        if path == "physics":
            m, d = env.env.sim.model._model, env.env.sim.data._data
            for _ in range(STEPS * substeps):
                mujoco.mj_step(m, d)
        else:
            for a in actions:
                env.step(a)

    seconds: dict[str, list[float]] = {p: [] for p in PATHS}

    def one_round() -> None:
        for path in PATHS:
            envs[path].reset(0)
            start = time.perf_counter()
            run(path)
            seconds[path].append(time.perf_counter() - start)

    for path in ("reference", "fast"):  # numba compiled, caches warm
        envs[path].reset(0)
        run(path)
    benchmark.pedantic(one_round, rounds=ROUNDS, iterations=1)
    ms = {p: float(np.median(s)) / STEPS * 1e3 for p, s in seconds.items()}
    words = {"reference": f"{task} control step, robosuite env.step (--sim reference)",
             "fast": f"{task} control step, fgbench's compiled step (--sim fast)",
             "physics": f"{task} raw physics, mj_step x {substeps} (no controller)"}
    figures = [dict(id=f"control/{task}/{p}", figure=words[p], group="throughput", kind="time", unit="ms",
                    value=ms[p]) for p in PATHS]
    figures[1].update(baseline=[f"control/{task}/reference", f"control/{task}/physics"],
                      target={"on": "ratio", "op": "<=", "value": 1 / 3, "text": "<= 1/3 of env.step (>= 3x)"},
                      notes=["ratio = fast / env.step; ratio_2 = fast / raw physics (1.0 would be the floor); "
                             f"medians of {ROUNDS} interleaved rounds"])
    for sim in ("reference", "fast"):
        envs[sim].close()
    set_figure(benchmark, id=f"control/{task}/round", group="throughput", kind="time", unit="ms", work=STEPS,
               figure=f"{task}: one interleaved round of the three paths (per control step)", figures=figures)
