"""`fgbench bench`: the performance benchmarks of benchmarks/ as one table -> results/bench.csv.

The benchmarks are pytest-benchmark tests (`make bench` runs them alone). This module runs them in
a subprocess with `--benchmark-json` and `--junitxml`, turns every benchmark into a figure, adds the
ratios against the baselines measured in the same run, and writes one CSV row per figure, with the
machine's load average and the provenance of the run beside every number.

What a benchmark puts into `benchmark.extra_info` (all optional; benchmarks/benchutil.set_figure):

    id              figure id, e.g. "latency/failguard-paper" (default: the test's name)
    figure          what was measured, in words
    group           latency, overhead, throughput, rendering, training, scaling
    kind            "time": value = round time / work, in `unit` (s, ms, us, or e.g. "ms/step")
                    "rate": value = work / round time, in `unit` (e.g. "steps/s")
    unit, work      see kind (work defaults to 1)
    baseline        id of the figure to compare with, or a list of ids (the first two are kept)
    baseline_scale  the baseline is multiplied by this first (2 for ideal 2-worker scaling, n/n0
                    for linear scaling in size): ratio = value / (baseline value x scale)
    target          {"on": "value" | "ratio", "op": "<" | "<=" | ">" | ">=", "value": x, "text": "..."}
    notes           list of strings
    peak_rss_mb, peak_rss_growth_mb, worker_peak_rss_mb, loadavg_1m   copied into the row
    figures         more figures derived in the same benchmark, each a dict of the keys above plus
                    "value" (already in `unit`), e.g. a per-worker rate beside the wall-clock rate

The round time is the median over the benchmark's rounds. A "rate" ratio is a speed ratio
(monitored / unmonitored steps/s: 1 - ratio is the overhead); a "time" ratio a time ratio.
Tests that were skipped (e.g. "not run: weights absent") or failed become rows that say so.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from fgbench.errors import FgbenchError

BENCH_DIR = Path(__file__).resolve().parent.parent / "benchmarks"
TIME_SCALE = {"s": 1.0, "ms": 1e3, "us": 1e6, "ns": 1e9}
GROUP_ORDER = ["latency", "overhead", "throughput", "rendering", "training", "scaling"]
MODULE_GROUPS = {  # for rows of skipped or failed tests, which carry no extra_info
    "test_detector_latency": "latency", "test_monitoring_overhead": "overhead",
    "test_rollout_throughput": "throughput", "test_rendering": "rendering", "test_training": "training",
    "test_scaling": "scaling", "test_sharing": "training",
    "test_control_step": "throughput", "test_bundle_scoring": "throughput",
}
COLUMNS = ["group", "id", "figure", "value", "unit", "kind", "baseline", "ratio", "baseline_2", "ratio_2", "target", "met",
           "status", "notes", "peak_rss_mb", "peak_rss_growth_mb", "worker_peak_rss_mb", "rounds", "round_median_s",
           "round_mean_s", "round_stddev_s", "round_min_s", "loadavg_1m", "test"]
OPS = {"<": lambda a, b: a < b, "<=": lambda a, b: a <= b, ">": lambda a, b: a > b, ">=": lambda a, b: a >= b}


# -- JSON -> figures -------------------------------------------------------------------------------
def _time_scale(unit: str) -> float:
    prefix = unit.split("/")[0].strip()
    if prefix not in TIME_SCALE:
        raise FgbenchError(f"benchmark unit {unit!r}: a time must be in s, ms, us or ns (optionally '/thing')")
    return TIME_SCALE[prefix]


def _seconds_per_work(kind: str, unit: str, value: float) -> float:
    """A figure as seconds per unit of work, the common currency of ratios between kinds."""
    if kind == "rate":
        return 1.0 / value if value else math.inf
    return value / _time_scale(unit)


def _sig(x, digits: int = 4):
    return float(f"{x:.{digits}g}") if isinstance(x, (int, float)) and math.isfinite(x) else x


def _figure(info: dict, value: float, test: str, stats: dict | None) -> dict:
    kind = info.get("kind", "time")
    if kind not in ("time", "rate"):
        raise FgbenchError(f"benchmark {test}: kind {kind!r} must be 'time' or 'rate'")
    baselines = info.get("baseline") or []
    baselines = [baselines] if isinstance(baselines, str) else list(baselines)
    row = {
        "group": info.get("group", "other"), "id": info.get("id", test), "figure": info.get("figure", test),
        "value": value, "unit": info.get("unit", "s"), "kind": kind, "status": "ok",
        "notes": "; ".join(info.get("notes", [])), "test": test,
        "_baselines": baselines[:2], "_scale": float(info.get("baseline_scale", 1.0)), "_target": info.get("target"),
    }
    for key in ("peak_rss_mb", "peak_rss_growth_mb", "worker_peak_rss_mb", "loadavg_1m"):
        if key in info:
            row[key] = info[key]
    if stats:
        row.update(rounds=stats["rounds"], round_median_s=stats["median"], round_mean_s=stats["mean"],
                   round_stddev_s=stats["stddev"], round_min_s=stats["min"])
    return row


def _measured(bench: dict) -> list[dict]:
    info, stats, test = dict(bench.get("extra_info") or {}), bench["stats"], bench["name"]
    kind, unit, work = info.get("kind", "time"), info.get("unit", "s"), float(info.get("work", 1))
    seconds = float(stats["median"])
    if kind == "rate":
        value = work / seconds if seconds > 0 else math.inf
    else:
        value = seconds / work * _time_scale(unit)
    rows = [_figure({**info, "kind": kind, "unit": unit}, value, test, stats)]
    for extra in info.get("figures", []):
        derived = {k: v for k, v in extra.items() if k != "value"}
        for key in ("loadavg_1m",):
            derived.setdefault(key, info.get(key))
        rows.append(_figure(derived, float(extra["value"]), test, None))
        rows[-1]["notes"] = "; ".join(filter(None, [rows[-1]["notes"], "derived in the same benchmark"]))
    return rows


def _ratio(row: dict, base: dict, scale: float) -> float:
    """time: row / (base x scale); rate: row / (base x scale) as speeds, whatever units they carry."""
    mine = _seconds_per_work(row["kind"], row["unit"], row["value"])
    theirs = _seconds_per_work(base["kind"], base["unit"], base["value"])
    if row["kind"] == "time":
        return mine / (theirs * scale) if theirs else math.nan
    return theirs / (mine * scale) if mine else math.nan


def figure_rows(report: dict, tests: dict[str, tuple[str, str]] | None = None) -> list[dict]:
    """pytest-benchmark's JSON report (and the outcomes of tests that produced no benchmark,
    {test name: (outcome, message)}) -> table rows, ratios against baselines filled in."""
    rows = [r for bench in report.get("benchmarks", []) for r in _measured(bench)]
    by_id = {}
    for r in rows:
        if r["id"] in by_id:
            raise FgbenchError(f"two benchmarks report the figure id {r['id']!r} ({by_id[r['id']]['test']}, {r['test']})")
        by_id[r["id"]] = r
    for r in rows:
        missing = []
        for i, base_id in enumerate(r.pop("_baselines")):
            suffix = "" if i == 0 else "_2"
            r["baseline" + suffix] = base_id
            base = by_id.get(base_id)
            if base is None:
                r["ratio" + suffix] = math.nan
                missing.append(base_id)
            else:  # the scale is the primary baseline's (e.g. 2 workers vs 1); a second compares as is
                r["ratio" + suffix] = _ratio(r, base, r["_scale"] if i == 0 else 1.0)
        if missing:
            r["notes"] = "; ".join(filter(None, [r["notes"], "baseline not measured in this run: " + ", ".join(missing)]))
        target = r.pop("_target")
        r.pop("_scale")
        if target:
            r["target"] = target.get("text") or f"{target['on']} {target['op']} {target['value']}"
            x = r["value"] if target.get("on", "value") == "value" else r.get("ratio", math.nan)
            r["met"] = "" if not isinstance(x, (int, float)) or math.isnan(x) else \
                ("yes" if OPS[target["op"]](x, float(target["value"])) else "no")
    measured = {r["test"] for r in rows}
    for name, (outcome, message) in (tests or {}).items():
        if outcome == "passed" or name.split("::")[-1] in measured:
            continue
        module, _, test = name.rpartition("::")
        status = message if outcome == "skipped" and message.startswith("not run") else f"{outcome}: {message}"
        rows.append({"group": MODULE_GROUPS.get(module.rsplit(".", 1)[-1], "other"), "id": test, "figure": test,
                     "value": math.nan, "unit": "", "status": status.strip(), "notes": "", "test": test})
    rank = {g: i for i, g in enumerate(GROUP_ORDER)}
    rows.sort(key=lambda r: rank.get(r["group"], len(rank)))  # stable: benchmark order within a group
    for r in rows:
        for key in ("value", "ratio", "ratio_2"):
            if key in r:
                r[key] = _sig(r[key])
    return rows


def junit_outcomes(path: Path) -> dict[str, tuple[str, str]]:
    """A JUnit XML report -> {"module::test": (passed | skipped | failed | error, message)}."""
    out = {}
    for case in ET.parse(path).getroot().iter("testcase"):
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        outcome, message = "passed", ""
        for tag in ("skipped", "failure", "error"):
            el = case.find(tag)
            if el is not None:
                outcome = {"failure": "failed"}.get(tag, tag)
                lines = (el.get("message") or el.text or "").strip().splitlines()
                message = lines[0] if lines else ""
                break
        out[name] = (outcome, message)
    return out


# -- the run ---------------------------------------------------------------------------------------
def run_pytest(json_path: Path, junit_path: Path, quick: bool = False, select: str | None = None,
               pytest_args: tuple[str, ...] = ()) -> int:
    """Run benchmarks/ in a fresh process on one thread; its output goes to this terminal."""
    cmd = [sys.executable, "-m", "pytest", str(BENCH_DIR), "-p", "no:cacheprovider", "-q",
           f"--benchmark-json={json_path}", f"--junitxml={junit_path}", "--benchmark-columns=median,rounds"]
    if quick:
        cmd.append("--benchmark-max-time=0.25")
    if select:
        cmd += ["-k", select]
    cmd += list(pytest_args)
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env[var] = "1"
    env["FGBENCH_BENCH_QUICK"] = "1" if quick else "0"
    env["FGBENCH_BACKEND"] = "local"  # the figures are of local worker processes, whatever the user's backend
    env.pop("FGBENCH_RAY_ADDRESS", None)
    # the benchmarks run in the repository; the artifact cache stays the one this command would use
    from fgbench.cache import cache_root

    env["FGBENCH_CACHE"] = str(cache_root().resolve())
    return subprocess.run(cmd, cwd=BENCH_DIR.parent, env=env).returncode


def run_bench(quick: bool = False, select: str | None = None, out: Path | None = None,
              pytest_args: tuple[str, ...] = ()) -> tuple[Path, list[dict], int]:
    """Run the benchmarks and write the figures table; returns (csv path, rows, pytest's exit code)."""
    from fgbench.provenance import provenance
    from fgbench.results import results_dir

    if not BENCH_DIR.is_dir():
        raise FgbenchError(f"no benchmarks/ beside the fgbench package ({BENCH_DIR}); `fgbench bench` runs from a "
                           "checkout of the repository (pip install -e .)")
    try:
        import pytest_benchmark  # noqa: F401
    except ImportError:
        raise FgbenchError("pytest-benchmark is not installed: pip install -e '.[test]'") from None
    out = Path(out) if out else results_dir() / "bench.csv"
    load_start = os.getloadavg()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fgbench-bench-") as tmp:
        json_path, junit_path = Path(tmp) / "bench.json", Path(tmp) / "junit.xml"
        rc = run_pytest(json_path, junit_path, quick=quick, select=select, pytest_args=pytest_args)
        if not json_path.exists():
            raise FgbenchError(f"the benchmarks exited with code {rc} and wrote no results (see the output above)")
        report = json.loads(json_path.read_text())
        tests = junit_outcomes(junit_path) if junit_path.exists() else {}
    rows = figure_rows(report, tests)
    run = {"loadavg_start_1m": round(load_start[0], 2), "loadavg_start_5m": round(load_start[1], 2),
           "loadavg_start_15m": round(load_start[2], 2), "loadavg_end_1m": round(os.getloadavg()[0], 2),
           "cpus": os.cpu_count(), "quick": bool(quick), "bench_seconds": round(time.perf_counter() - start, 1),
           "cpu_model": (report.get("machine_info", {}).get("cpu", {}) or {}).get("brand_raw", ""),
           **provenance()}
    for r in rows:
        r.update(run)
    kept = _rows_not_remeasured(out, rows) if select else []
    write_csv(kept + rows, out)
    return out, rows, rc


def _rows_not_remeasured(path: Path, rows: list[dict]) -> list[dict]:
    """The rows of an earlier table at `path` whose figures this (selective) run did not measure:
    `-k` updates its figures and keeps the others, each row with its own run's provenance."""
    import pandas as pd

    if not path.exists():
        return []
    old = pd.read_csv(path, keep_default_na=False)
    ids = {r["id"] for r in rows}
    return [r for r in old.to_dict("records") if r["id"] not in ids]


def write_csv(rows: list[dict], path: Path) -> Path:
    import pandas as pd

    from fgbench.cache import atomic_path

    df = pd.DataFrame(rows)
    cols = [c for c in COLUMNS if c in df.columns] + [c for c in df.columns if c not in COLUMNS]
    with atomic_path(path) as tmp:
        df[cols].to_csv(tmp, index=False)
    return Path(path)


# -- printing --------------------------------------------------------------------------------------
def _fmt(x) -> str:
    if not isinstance(x, (int, float)) or (isinstance(x, float) and math.isnan(x)):
        return ""
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:,.0f}"


def table(rows: list[dict]):
    """A rich Table of the figures, one section per group (the CSV has every column)."""
    from rich.markup import escape
    from rich.table import Table

    t = Table(title="fgbench bench", show_lines=False)
    t.add_column("figure", overflow="fold", ratio=3)
    t.add_column("value", justify="right", no_wrap=True)
    t.add_column("unit", no_wrap=True)
    t.add_column("vs baseline (same run)", overflow="fold", ratio=2)
    t.add_column("target", overflow="fold")
    group = None
    for r in rows:
        if r["group"] != group:
            if group is not None:
                t.add_section()
            group = r["group"]
            t.add_row(f"[bold]{escape(group)}[/]", "", "", "", "")
        versus = []
        for suffix in ("", "_2"):
            if r.get("baseline" + suffix):
                versus.append(f"{_fmt(r.get('ratio' + suffix)) or '?'}x {r['baseline' + suffix]}")
        status = r.get("status", "ok")
        value = _fmt(r["value"]) if status == "ok" else ""
        figure = escape(r["figure"]) if status == "ok" else \
            f"{escape(r['figure'])}: [yellow]{escape(status if len(status) <= 90 else status[:87] + '...')}[/]"
        target = escape(r.get("target", "") or "")
        if r.get("met") in ("yes", "no"):
            target += " " + ("[green]met[/]" if r["met"] == "yes" else "[red]not met[/]")
        t.add_row(figure, value, escape(r.get("unit", "") or ""), escape("; ".join(versus)), target)
    return t


def load_line(rows: list[dict]) -> str:
    if not rows:
        return ""
    r = rows[0]
    cpus = r.get("cpus") or 1
    line = (f"load average at start {r['loadavg_start_1m']} / {r['loadavg_start_5m']} / {r['loadavg_start_15m']} "
            f"(1 / 5 / 15 min), at end {r['loadavg_end_1m']}, on {cpus} CPUs")
    if max(r["loadavg_start_1m"], r["loadavg_end_1m"]) > 0.5 * cpus:
        line += ": the machine was busy, so these timings are contended"
    return line
