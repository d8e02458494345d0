"""Monitoring overhead: online rollouts with a detector calling step() every control step, against
the same rollouts without one.

The loop is the restart protocol's (fgbench.protocols.restart.run_attempt): reset, policy.act, the
monitor's step() on the frame [h, a], env.step; never stopped (tau = inf), ending at success or
at the smoke horizon. The monitor does not change the actions, so both runs take the same steps.
Target (issue 8): FailGuard at the default profile's size at most 5 % slower (ratio >= 0.95).
`*_steps_only` figures leave the env resets out (robosuite hard resets are a large fixed cost
per episode), which makes the relative overhead larger; `*_cpu` figures count this process's CPU
time instead of wall time, which other jobs on the machine disturb far less.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from benchutil import set_figure, size

N_EPISODES = size(4, 2)
ROUNDS = size(5, 1)
MONITORS = {
    "failguard-default-profile": ("failguard", "default"),
    "failguard-paper": ("failguard", "paper"),
    "mahalanobis": ("mahalanobis", "default"),
}
TARGET = {"on": "ratio", "op": ">=", "value": 0.95, "text": "<= 5 % slower"}


class _TimedEnv:
    """A TaskEnv that also adds up the time its resets take."""

    def __init__(self, env):
        self.inner = env
        self.reset_seconds = 0.0

    def reset(self, seed):
        start = time.perf_counter()
        obs = self.inner.reset(seed)
        self.reset_seconds += time.perf_counter() - start
        return obs

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _monitor(spec, feature_dim: int):
    """A detector fitted (or, for FailGuard, given untrained weights: same cost) on random features."""
    from fgbench.data import Rollout
    from fgbench.detector import get_detector
    from fgbench.profile import PROFILES

    name, profile = spec
    config = dict(PROFILES.get("default").detector_config.get(name, {})) if profile == "default" else {}
    rng = np.random.default_rng(0)
    train = [Rollout(features=rng.normal(size=(200, feature_dim)), success=True, action_dim=7)
             for _ in range(10)]
    det = get_detector(name)(seed=0, **config)
    if name == "failguard":
        from fgbench.baselines.failguard import FailGuardNet

        det._standardise_fit(train)
        det.net = FailGuardNet(feature_dim, det.cfg).eval()
    else:
        det.fit(train)
    return det


@pytest.fixture(scope="module")
def loop(smoke_policy, smoke_horizon):
    from fgbench.envs import EnvConfig, TaskEnv
    from fgbench.policy import load_policy

    policy = load_policy(smoke_policy)
    env = _TimedEnv(TaskEnv(EnvConfig("lift")))
    yield policy, env, smoke_horizon
    env.inner.env.close()


@pytest.mark.parametrize("label", [m for m in MONITORS if MONITORS[m] is not None])
def test_monitored_rollouts(benchmark, label, loop):
    """Rounds with the monitor are timed by pytest-benchmark; before each, the same episodes run
    without a monitor (pedantic's untimed setup, timed here): the pairs see the same machine load."""
    from fgbench.protocols.restart import AttemptPlan, run_attempt

    policy, env, horizon = loop
    monitor = _monitor(MONITORS[label], policy.feature_dim)
    plans = [AttemptPlan(0, 500 + i, None) for i in range(N_EPISODES)]
    timings = {None: [], "monitored": []}  # (total seconds, seconds without resets, CPU seconds) per round
    steps = {}

    def episodes(with_monitor):
        env.reset_seconds = 0.0
        start, cpu = time.perf_counter(), time.process_time()
        mon = monitor if with_monitor else None
        steps[with_monitor] = sum(run_attempt(env, policy, mon, p, horizon, tau=float("inf"), stop=False).steps
                                  for p in plans)
        total = time.perf_counter() - start
        timings["monitored" if with_monitor else None].append(
            (total, total - env.reset_seconds, time.process_time() - cpu))

    warmup = size(1, 0)
    benchmark.pedantic(lambda: episodes(True), setup=lambda: episodes(False), rounds=ROUNDS, iterations=1,
                       warmup_rounds=warmup)
    assert steps[True] == steps[False]  # the monitor does not change what the policy does
    work = steps[True]
    med = {k: np.median(np.array(v[warmup:]), axis=0) for k, v in timings.items()}  # warm-up rounds left out
    base = f"overhead/lift/{label}/unmonitored"
    notes = ["ratio = speed with the monitor / without, paired rounds (1 - ratio = overhead)"]
    target = {"target": TARGET} if label == "failguard-default-profile" else {}
    figures = [
        dict(id=base, group="overhead", kind="rate", unit="steps/s", value=work / med[None][0],
             figure=f"lift online rollouts without a monitor (paired with {label}), resets included"),
        dict(id=f"overhead/lift/{label}_steps_only", group="overhead", kind="rate", unit="steps/s",
             value=work / med["monitored"][1], baseline=base + "_steps_only", notes=notes,
             figure=f"lift online rollouts, monitor: {label}, env resets excluded", **target),
        dict(id=base + "_steps_only", group="overhead", kind="rate", unit="steps/s", value=work / med[None][1],
             figure=f"lift online rollouts without a monitor (paired with {label}), env resets excluded"),
        dict(id=f"overhead/lift/{label}_cpu", group="overhead", kind="rate", unit="steps/CPU-s",
             value=work / med["monitored"][2], baseline=base + "_cpu", notes=notes + ["CPU time: robust to other load"],
             figure=f"lift online rollouts, monitor: {label}, per CPU second of this process, resets included"),
        dict(id=base + "_cpu", group="overhead", kind="rate", unit="steps/CPU-s", value=work / med[None][2],
             figure=f"lift online rollouts without a monitor (paired with {label}), per CPU second"),
    ]
    set_figure(benchmark, id=f"overhead/lift/{label}", group="overhead", kind="rate", unit="steps/s", work=work,
               baseline=base, notes=notes, figures=figures, **target,
               figure=f"lift online rollouts, monitor: {label}, {N_EPISODES} episodes ({work} steps), resets included")
