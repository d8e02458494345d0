"""Scaling: wall time of collecting rollouts against their number and against the horizon.

Rollouts of the smoke profile's Lift policy through fgbench.parallel.run_parallel with one worker
(this process, environment already built), fixed-length as the protocols collect them. Each size's
ratio is against the smallest size scaled by the size ratio: 1.0 = exactly linear, below 1 = fixed
costs (resets, start-up) amortised, above 1 = worse than linear.
"""

from __future__ import annotations

import pytest
from benchutil import set_figure, size

N_ROLLOUTS = size([2, 4, 8], [1, 2, 4])
HORIZONS = size([40, 80, 160], [20, 40, 80])
N_FOR_HORIZON = size(2, 1)


def _collect(policy_path, n: int, horizon: int):
    from fgbench.parallel import run_parallel
    from fgbench.rollout import CollectConfig, run_policy_episode

    config = CollectConfig("lift", "low_dim", "in_domain", n=n, seed=200, fixed_length=True, horizon=horizon,
                           record_frames=False)
    jobs = [(str(policy_path), "bench", config, config.seed + i) for i in range(n)]
    return run_parallel(run_policy_episode, jobs, workers=1, description=f"{n} x {horizon}")


@pytest.fixture(scope="module")
def warm(smoke_policy):
    _collect(smoke_policy, 1, 5)  # policy loaded, env built
    return smoke_policy


@pytest.mark.parametrize("n", N_ROLLOUTS)
def test_scaling_rollouts(benchmark, n, warm, smoke_horizon):
    benchmark.pedantic(lambda: _collect(warm, n, smoke_horizon), rounds=1, iterations=1)
    info = dict(id=f"scaling/rollouts_{n}", group="scaling", kind="time", unit="s",
                figure=f"collect {n} lift rollouts x {smoke_horizon} steps (1 worker), wall time")
    if n != N_ROLLOUTS[0]:
        info.update(baseline=f"scaling/rollouts_{N_ROLLOUTS[0]}", baseline_scale=n / N_ROLLOUTS[0])
    set_figure(benchmark, **info)


@pytest.mark.parametrize("horizon", HORIZONS)
def test_scaling_horizon(benchmark, horizon, warm):
    n = N_FOR_HORIZON
    benchmark.pedantic(lambda: _collect(warm, n, horizon), rounds=1, iterations=1)
    info = dict(id=f"scaling/horizon_{horizon}", group="scaling", kind="time", unit="s",
                figure=f"collect {n} lift rollout(s) x {horizon} steps (1 worker), wall time")
    if horizon != HORIZONS[0]:
        info.update(baseline=f"scaling/horizon_{HORIZONS[0]}", baseline_scale=horizon / HORIZONS[0])
    set_figure(benchmark, **info)
