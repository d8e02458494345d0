"""Helpers shared by the benchmark modules (sizes, memory peaks, figure descriptions)."""

from __future__ import annotations

import os
import resource
from contextlib import contextmanager
from pathlib import Path

QUICK = os.environ.get("FGBENCH_BENCH_QUICK", "") not in ("", "0")


def size(full, quick):
    """A benchmark size: `full` normally, `quick` under FGBENCH_BENCH_QUICK=1."""
    return quick if QUICK else full


# -- memory -----------------------------------------------------------------------------------------
def _status_kb(field: str, pid: str = "self") -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return None


def reset_peak_rss() -> bool:
    """Reset this process's peak resident set size (VmHWM) to its current size (Linux >= 4.0)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_rss_mb() -> float:
    """Peak resident set size of this process since the last reset (else since it started), MB."""
    kb = _status_kb("VmHWM")
    if kb is None:  # no /proc: ru_maxrss, the peak since the process started (KB on Linux)
        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024


@contextmanager
def measure_memory(extra_info: dict):
    """Record the stage's peak RSS (`peak_rss_mb`) and its growth over the RSS at its start
    (`peak_rss_growth_mb`) into extra_info. Covers torch and numpy buffers alike, unlike tracemalloc."""
    resettable = reset_peak_rss()
    start_kb = _status_kb("VmRSS")
    try:
        yield
    finally:
        peak = peak_rss_mb()
        extra_info["peak_rss_mb"] = round(peak, 1)
        if resettable and start_kb is not None:
            extra_info["peak_rss_growth_mb"] = round(peak - start_kb / 1024, 1)
        else:
            extra_info.setdefault("notes", []).append("peak RSS since process start (could not reset VmHWM)")


def episode_with_peak_rss(job):
    """fgbench.rollout.run_policy_episode in a worker, returning (episode, the worker's peak RSS in MB)."""
    from fgbench.rollout import run_policy_episode

    return run_policy_episode(job), peak_rss_mb()


def set_figure(benchmark, **info):
    """Fill benchmark.extra_info with a figure's description (keys: see fgbench/bench.py)."""
    notes = info.pop("notes", None)
    benchmark.extra_info.update(info)
    if notes:
        benchmark.extra_info.setdefault("notes", []).extend([notes] if isinstance(notes, str) else notes)
