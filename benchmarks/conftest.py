"""Shared fixtures of the performance benchmarks (`make bench`, `fgbench bench`).

Every benchmark records in `benchmark.extra_info` what `fgbench.bench` needs to turn its timing
into one figure of results/bench.csv (see fgbench/bench.py for the keys; benchutil.py has the helpers): a label, the unit, how
much work one round does, the baseline it is compared with, its target and notes.

FGBENCH_BENCH_QUICK=1 (`fgbench bench --quick`) shrinks every size for a run of a couple of
minutes. Rollout benchmarks use the smoke profile's tiny Lift policy from the ordinary artifact
cache (FGBENCH_CACHE, default .fgbench_cache), trained once if absent.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest


# -- common fixtures -------------------------------------------------------------------------------
@pytest.fixture(scope="session", autouse=True)
def one_thread():
    """Benchmarks run on one CPU thread, as rollout workers do."""
    import torch

    from fgbench.parallel import single_thread

    before = torch.get_num_threads()
    single_thread()
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _load_average(request):
    """Each figure records the machine's load when it was taken: contended timings say so."""
    if "benchmark" in request.fixturenames:
        bench = request.getfixturevalue("benchmark")
        bench.extra_info["loadavg_1m"] = round(os.getloadavg()[0], 2)
    yield


@pytest.fixture(scope="session")
def smoke_profile():
    from fgbench.profile import PROFILES

    return PROFILES.get("smoke")


@pytest.fixture(scope="session")
def smoke_policy(smoke_profile) -> Path:
    """The smoke profile's Lift low-dim BC policy (what `fgbench run --profile smoke` trains), cached."""
    from fgbench.pipeline import ensure_policy

    p = smoke_profile
    start = time.perf_counter()
    path = ensure_policy("lift", "low_dim", n_demos=p.demos, **p.policy_config.get("low_dim", {}))
    print(f"smoke policy {path} ready in {time.perf_counter() - start:.1f} s")
    return path


@pytest.fixture(scope="session")
def smoke_horizon(smoke_profile) -> int:
    return int(smoke_profile.horizon.get("lift", 80))
