"""One control step per task on three paths, side by side in one run: robosuite's own `env.step`
(`--sim reference`), fgbench's compiled control step (`--sim fast`, fgbench.fastcontrol), and raw
physics (`mujoco.mj_step` x the substeps of a control step, no controller at all: the floor).

Each round resets the environment to one seeded state (not timed) and steps a fixed sequence of
small random actions, the same on every path, so the paths follow the same trajectory. Low-dim
observations, one thread. Target: fast >= 3x robosuite's env.step on every task.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from benchutil import set_figure, size

TASKS = ["lift", "can", "square", "tool_hang", "transport"]
STEPS = size(100, 25)
ROUNDS = size(5, 2)
_ENVS: dict = {}


def _env(task: str, sim: str):
    from fgbench.envs import EnvConfig, TaskEnv

    if (task, sim) not in _ENVS:
        _ENVS[(task, sim)] = TaskEnv(EnvConfig(task, sim=sim))
    return _ENVS[(task, sim)]


@pytest.mark.parametrize("path", ["reference", "fast", "physics"])
@pytest.mark.parametrize("task", TASKS)
def test_control_step(benchmark, task, path):
    env = _env(task, "fast" if path == "fast" else "reference")
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (STEPS, env.action_dim))
    substeps = int(env.env.control_timestep / env.env.model_timestep)

    def reset():
        env.reset(0)

    if path == "physics":
        def run():
            m, d = env.env.sim.model._model, env.env.sim.data._data
            for _ in range(STEPS):
                for _ in range(substeps):
                    mujoco.mj_step(m, d)
    else:
        def run():
            for a in actions:
                env.step(a)

    if path != "physics":
        run()  # numba compiled, caches warm
    benchmark.pedantic(run, setup=reset, rounds=ROUNDS, iterations=1)
    info = dict(id=f"control/{task}/{path}", group="throughput", kind="time", unit="ms", work=STEPS,
                figure={"reference": f"{task} control step, robosuite env.step (--sim reference)",
                        "fast": f"{task} control step, fgbench's compiled step (--sim fast)",
                        "physics": f"{task} raw physics, mj_step x {substeps} (no controller)"}[path])
    if path == "fast":
        info.update(baseline=[f"control/{task}/reference", f"control/{task}/physics"],
                    target={"on": "ratio", "op": "<=", "value": 1 / 3, "text": "<= 1/3 of env.step (>= 3x)"},
                    notes=["ratio = fast / env.step; ratio_2 = fast / raw physics (1.0 would be the floor)"])
    set_figure(benchmark, **info)
