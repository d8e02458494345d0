"""Sharing the cores: a policy training alone, two at once (two runs on one machine), beside a busy
process, and two at once with spinning OpenMP threads (fgbench's setting before it chose sleeping ones).

Each case starts fresh processes that train the smoke profile's lift low-dim policy on its cached
demos, as `fgbench run --profile smoke` does, with fgbench's own thread settings (not the
benchmark session's one-thread pin), and reports the training's seconds as the process measured
them (the slower of a pair; start-up excluded). Two runs on a 2-core machine can at best share it:
the target is two trainings at once in at most 2.2x the time of one alone.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import pytest
from benchutil import QUICK, set_figure

from fgbench.parallel import THREAD_VARS

TRAIN = """
    import sys, time
    from fgbench.demos import load_demos
    from fgbench.pipeline import policy_config
    from fgbench.policy import train_policy

    demos, steps = sys.argv[1], int(sys.argv[2])
    config = policy_config("lift", "low_dim", steps=steps)
    train, valid = load_demos(demos, list(config.obs_keys), "train"), load_demos(demos, list(config.obs_keys), "valid")
    start = time.perf_counter()
    train_policy(config, train, valid)
    print("TRAIN_SECONDS", time.perf_counter() - start)
"""
BUSY = "import time\nend = time.time() + 600\nwhile time.time() < end: pass\n"


@pytest.fixture(scope="module")
def demos(smoke_profile):
    from fgbench.pipeline import ensure_demos

    return ensure_demos("lift", "low_dim", smoke_profile.demos)


@pytest.fixture(scope="module")
def steps(smoke_profile) -> int:
    return 300 if QUICK else int(smoke_profile.policy_config.get("low_dim", {}).get("steps", 1500))


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}  # as a user's shell has it
    return {**env, **extra}


def _train_at_once(demos, steps: int, n: int, **env) -> float:
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(TRAIN), str(demos), str(steps)],
                              env=_env(**env), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(n)]
    seconds = []
    for p in procs:
        out, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-2000:]
        seconds += [float(line.split()[1]) for line in out.splitlines() if line.startswith("TRAIN_SECONDS")]
    return max(seconds)


CASES = {
    "alone": dict(n=1, figure="one policy training alone"),
    "two_at_once": dict(n=2, figure="two policy trainings at once (the slower)",
                        target={"on": "ratio", "op": "<=", "value": 2.2, "text": "<= 2.2x one alone"}),
    "beside_busy": dict(n=1, busy=True, figure="one policy training beside a busy single-threaded process"),
    "two_at_once_spinning": dict(n=2, env={"OMP_WAIT_POLICY": "ACTIVE"},
                                 figure="two trainings at once with spinning OpenMP threads (OMP_WAIT_POLICY=ACTIVE)"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_training_sharing_the_cores(benchmark, case, demos, steps):
    spec = CASES[case]
    if QUICK and case == "two_at_once_spinning":
        pytest.skip("not run: --quick leaves out the slow spinning case")
    busy = subprocess.Popen([sys.executable, "-c", BUSY]) if spec.get("busy") else None
    measured = {}
    try:
        if busy:
            time.sleep(0.5)
        benchmark.pedantic(lambda: measured.update(s=_train_at_once(demos, steps, spec["n"], **spec.get("env", {}))),
                           rounds=1, iterations=1)
    finally:
        if busy:
            busy.kill()
            busy.wait()
    derived = dict(id=f"sharing/train_{case}", group="training", kind="time", unit="s", value=measured["s"],
                   figure=f"{spec['figure']}: lift low_dim smoke policy, {steps} steps, training seconds",
                   notes=[f"{os.environ.get('OMP_WAIT_POLICY', 'unset')} OpenMP waits unless the case says otherwise; "
                          f"{os.cpu_count()} cores"])
    if case != "alone":
        derived["baseline"] = "sharing/train_alone"
    if "target" in spec:
        derived["target"] = spec["target"]
    set_figure(benchmark, id=f"sharing/wall_{case}", group="training", kind="time", unit="s",
               figure=f"{spec['figure']}: wall time with process start-up", figures=[derived])
