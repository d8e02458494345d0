"""What a method author waits for: one new detector scored on every cell of a bundle, from a cold
cache, with the bundle on disk (`fgbench bundle import`, then `fgbench run --bundle` per cell, each
a fresh process as a user would type them). Target: <= 10 minutes for the default profile's cells.

FGBENCH_BENCH_BUNDLE names the bundle folder (`fgbench bundle export`); without it the benchmark
is skipped and its row says so. FGBENCH_BENCH_DETECTOR picks the detector (default deep_svdd: a
neural one, trained like most new methods; any registered name works), one detector seed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
from benchutil import set_figure

BUNDLE = os.environ.get("FGBENCH_BENCH_BUNDLE", "")
DETECTOR = os.environ.get("FGBENCH_BENCH_DETECTOR", "deep_svdd")


@pytest.mark.skipif(not BUNDLE, reason="not run: set FGBENCH_BENCH_BUNDLE to a folder `fgbench bundle export` wrote")
def test_score_a_new_detector_on_a_bundle(benchmark, tmp_path):
    from fgbench.bundle import cells_of

    cells = cells_of(BUNDLE)
    fgbench = [sys.executable, "-m", "fgbench.cli"]
    seconds: dict[str, float] = {}

    def cold_round() -> None:
        env = {**os.environ, "FGBENCH_CACHE": str(tmp_path / f"cache-{len(seconds)}"),
               "FGBENCH_RESULTS": str(tmp_path / f"results-{len(seconds)}")}
        start = time.perf_counter()
        subprocess.run([*fgbench, "bundle", "import", BUNDLE], env=env, check=True, capture_output=True)
        seconds["import"] = time.perf_counter() - start
        for task, modality in cells:
            start = time.perf_counter()
            done = subprocess.run([*fgbench, "run", "--bundle", BUNDLE, "-t", task, "-m", modality, "-d", DETECTOR,
                                   "--seeds", "1"], env=env, capture_output=True, text=True)
            assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
            seconds[f"{task}/{modality}"] = time.perf_counter() - start

    benchmark.pedantic(cold_round, rounds=1, iterations=1)
    total = sum(seconds.values())
    figures = [dict(id=f"bundle/{DETECTOR}/{name}", group="throughput", kind="time", unit="s", value=s,
                    figure=f"{'import (verify every hash), all cells' if name == 'import' else name + ': run --bundle'}"
                           f" [{DETECTOR}, 1 seed, cold cache]") for name, s in seconds.items()]
    figures.append(dict(id=f"bundle/{DETECTOR}/total", group="throughput", kind="time", unit="s", value=total,
                        figure=f"{DETECTOR} scored on every bundled cell ({len(cells)}), cold cache, bundle on disk",
                        target={"on": "value", "op": "<=", "value": 600, "text": "<= 10 minutes"},
                        notes=[f"bundle {BUNDLE}; each command a fresh process"]))
    set_figure(benchmark, id=f"bundle/{DETECTOR}/round", group="throughput", kind="time", unit="s",
               figure=f"one cold round: import + {len(cells)} runs", figures=figures)
