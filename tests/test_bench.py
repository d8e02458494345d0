"""`fgbench bench`'s figures table from pytest-benchmark's JSON (hand-made: no benchmark runs here)."""

import json
import math

import pandas as pd
import pytest
from typer.testing import CliRunner

from fgbench import bench
from fgbench.cli import app
from fgbench.errors import FgbenchError


def _bench(name, median, **extra):
    stats = {"min": median * 0.9, "max": median * 1.2, "mean": median * 1.05, "stddev": median * 0.1,
             "rounds": 5, "median": median}
    return {"name": name, "fullname": f"benchmarks/x.py::{name}", "stats": stats, "extra_info": extra}


REPORT = {
    "machine_info": {"cpu": {"brand_raw": "Test CPU"}},
    "benchmarks": [
        _bench("test_policy_act_latency", 100e-6, id="latency/policy.act", group="latency", kind="time", unit="ms",
               figure="policy.act"),
        _bench("test_step_latency[fg]", 800e-6, id="latency/fg", group="latency", kind="time", unit="ms",
               baseline="latency/policy.act", figure="failguard.step()",
               target={"on": "value", "op": "<", "value": 1.0, "text": "< 1 ms"}, loadavg_1m=1.5),
        _bench("test_step_latency[fg-paper]", 12e-3, id="latency/fg-paper", group="latency", kind="time", unit="ms",
               baseline="latency/policy.act", target={"on": "value", "op": "<", "value": 1.0, "text": "< 1 ms"}),
        _bench("test_parallel_rollouts[2]", 5.0, id="rollout/workers_2", group="throughput", kind="rate",
               unit="steps/s", work=640, baseline="rollout/workers_1", baseline_scale=2.0, peak_rss_mb=512.0,
               figures=[{"id": "rollout/workers_2_per_worker", "group": "throughput", "kind": "rate", "unit": "steps/s",
                         "value": 90.0, "baseline": "rollout/workers_1"}]),
        _bench("test_parallel_rollouts[1]", 8.0, id="rollout/workers_1", group="throughput", kind="rate",
               unit="steps/s", work=640, baseline=["rollout/bare", "rollout/mj"]),
        _bench("test_bare", 0.5, id="rollout/bare", group="throughput", kind="rate", unit="steps/s", work=100),
        _bench("test_monitored[none]", 2.0, id="overhead/none", group="overhead", kind="rate", unit="steps/s", work=300),
        _bench("test_monitored[fg]", 2.1, id="overhead/fg", group="overhead", kind="rate", unit="steps/s", work=300,
               baseline="overhead/none", target={"on": "ratio", "op": ">=", "value": 0.95, "text": "<= 5 % slower"}),
        _bench("test_scaling_rollouts[2]", 2.0, id="scaling/rollouts_2", group="scaling", kind="time", unit="s"),
        _bench("test_scaling_rollouts[8]", 7.0, id="scaling/rollouts_8", group="scaling", kind="time", unit="s",
               baseline="scaling/rollouts_2", baseline_scale=4.0),
        _bench("test_train_policy", 3.0, id="stage/train_policy", group="training", kind="time", unit="ms/step",
               work=1500, notes=["smoke config"]),
        _bench("test_plain", 0.25),  # a benchmark without any extra_info
    ],
}

JUNIT = """<?xml version="1.0" encoding="utf-8"?>
<testsuites><testsuite name="pytest" tests="4">
<testcase classname="benchmarks.test_detector_latency" name="test_step_latency[fg]" time="1.0"/>
<testcase classname="benchmarks.test_detector_latency" name="test_step_latency[saa_plus]" time="0.1">
  <skipped type="pytest.skip" message="not run: weights absent (SAM vit_b checkpoint not found)">skip</skipped>
</testcase>
<testcase classname="benchmarks.test_rendering" name="test_render[x]" time="0.1">
  <failure message="AssertionError: black frame&#10;more">trace</failure>
</testcase>
<testcase classname="benchmarks.test_training" name="test_fit[knn]" time="0.1"/>
</testsuite></testsuites>
"""


@pytest.fixture
def junit(tmp_path):
    path = tmp_path / "junit.xml"
    path.write_text(JUNIT)
    return path


def _by_id(rows):
    return {r["id"]: r for r in rows}


def test_values_follow_kind_unit_and_work():
    rows = _by_id(bench.figure_rows(REPORT))
    assert rows["latency/policy.act"]["value"] == pytest.approx(0.1)  # 100 us -> ms
    assert rows["latency/fg"]["value"] == pytest.approx(0.8)
    assert rows["rollout/workers_1"]["value"] == pytest.approx(80.0)  # 640 steps / 8 s
    assert rows["rollout/workers_2"]["value"] == pytest.approx(128.0)
    assert rows["stage/train_policy"]["value"] == pytest.approx(2.0)  # 3 s / 1500 steps, in ms
    assert rows["rollout/workers_2_per_worker"]["value"] == 90.0  # derived figures keep their value
    plain = rows["test_plain"]
    assert plain["value"] == 0.25 and plain["unit"] == "s" and plain["group"] == "other"
    assert rows["latency/fg"]["round_median_s"] == 800e-6 and rows["latency/fg"]["rounds"] == 5
    assert rows["latency/fg"]["loadavg_1m"] == 1.5 and rows["rollout/workers_2"]["peak_rss_mb"] == 512.0


def test_ratios_against_baselines_of_the_same_run():
    rows = _by_id(bench.figure_rows(REPORT))
    assert rows["latency/fg"]["ratio"] == pytest.approx(8.0)  # time / baseline time
    assert rows["rollout/workers_2"]["ratio"] == pytest.approx(0.8)  # 128 / (2 x 80): scaling efficiency
    assert rows["rollout/workers_2_per_worker"]["ratio"] == pytest.approx(90 / 80)
    assert rows["overhead/fg"]["ratio"] == pytest.approx(2.0 / 2.1, rel=1e-3)  # speed ratio
    assert rows["scaling/rollouts_8"]["ratio"] == pytest.approx(7.0 / 8.0)  # 1.0 would be linear
    w1 = rows["rollout/workers_1"]
    assert w1["baseline"] == "rollout/bare" and w1["ratio"] == pytest.approx(80 / 200)
    assert w1["baseline_2"] == "rollout/mj" and math.isnan(w1["ratio_2"])
    assert "baseline not measured in this run: rollout/mj" in w1["notes"]
    assert "baseline" not in rows["latency/policy.act"]


def test_targets_on_value_and_on_ratio():
    rows = _by_id(bench.figure_rows(REPORT))
    assert rows["latency/fg"]["met"] == "yes" and rows["latency/fg"]["target"] == "< 1 ms"
    assert rows["latency/fg-paper"]["met"] == "no"
    assert rows["overhead/fg"]["met"] == "yes"  # 0.952 >= 0.95
    assert "met" not in rows["rollout/bare"]


def test_skipped_and_failed_tests_become_rows_that_say_so(junit):
    tests = bench.junit_outcomes(junit)
    assert tests["benchmarks.test_rendering::test_render[x]"] == ("failed", "AssertionError: black frame")
    assert tests["benchmarks.test_detector_latency::test_step_latency[fg]"] == ("passed", "")
    rows = _by_id(bench.figure_rows(REPORT, tests))
    skipped = rows["test_step_latency[saa_plus]"]
    assert skipped["status"] == "not run: weights absent (SAM vit_b checkpoint not found)"
    assert skipped["group"] == "latency" and math.isnan(skipped["value"])
    assert rows["test_render[x]"]["status"] == "failed: AssertionError: black frame"
    assert rows["test_render[x]"]["group"] == "rendering"
    assert "test_fit[knn]" not in rows  # passed without a benchmark: nothing to report
    assert rows["latency/fg"]["status"] == "ok"


def test_rows_are_grouped_in_a_fixed_order():
    groups = [r["group"] for r in bench.figure_rows(REPORT)]
    order = [g for g in bench.GROUP_ORDER if g in groups] + ["other"]
    assert [g for i, g in enumerate(groups) if i == 0 or groups[i - 1] != g] == order


def test_bad_reports_fail_clearly():
    twice = {"benchmarks": [_bench("a", 1.0, id="x"), _bench("b", 1.0, id="x")]}
    with pytest.raises(FgbenchError, match="two benchmarks report the figure id 'x'"):
        bench.figure_rows(twice)
    with pytest.raises(FgbenchError, match="must be in s, ms, us or ns"):
        bench.figure_rows({"benchmarks": [_bench("a", 1.0, unit="minutes")]})
    with pytest.raises(FgbenchError, match="kind 'speed'"):
        bench.figure_rows({"benchmarks": [_bench("a", 1.0, kind="speed")]})


def test_table_and_load_line():
    rows = bench.figure_rows(REPORT)
    for r in rows:
        r.update(loadavg_start_1m=3.2, loadavg_start_5m=2.0, loadavg_start_15m=1.0, loadavg_end_1m=2.9, cpus=2)
    assert bench.table(rows).row_count == len(rows) + len({r["group"] for r in rows})  # a title row per group
    assert "contended" in bench.load_line(rows)
    for r in rows:
        r.update(loadavg_start_1m=0.1, loadavg_end_1m=0.2)
    assert "contended" not in bench.load_line(rows)


def test_bench_command_writes_the_csv_with_load_and_provenance(tmp_path, monkeypatch):
    calls = {}

    def fake_pytest(json_path, junit_path, quick=False, select=None, pytest_args=()):
        calls.update(quick=quick, select=select)
        json_path.write_text(json.dumps(REPORT))
        junit_path.write_text(JUNIT)
        return 0

    monkeypatch.setattr(bench, "run_pytest", fake_pytest)
    out = tmp_path / "bench.csv"
    # an earlier run's table: -k replaces the figures it measures and keeps the others
    pd.DataFrame([{"group": "scaling", "id": "other/kept", "value": 1.5, "git_commit": "earlier"},
                  {"group": "latency", "id": "latency/fg", "value": 99.0, "git_commit": "earlier"}]).to_csv(out, index=False)
    result = CliRunner().invoke(app, ["bench", "--quick", "-k", "latency", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert calls == {"quick": True, "select": "latency"}
    assert "load average at start" in result.output and f"wrote {out}" in result.output
    df = pd.read_csv(out)
    assert list(df.columns[:7]) == ["group", "id", "figure", "value", "unit", "kind", "baseline"]
    for col in ("loadavg_start_1m", "loadavg_start_5m", "loadavg_start_15m", "loadavg_end_1m", "cpus", "quick",
                "git_commit", "created", "torch", "mujoco", "cpu_model"):
        assert col in df.columns
    kept = df[df.id == "other/kept"]
    assert len(kept) == 1 and kept.value.iloc[0] == 1.5 and kept.git_commit.iloc[0] == "earlier"
    df = df[df.id != "other/kept"]
    assert df.quick.all() and (df.cpu_model == "Test CPU").all()
    assert (df.id == "latency/fg").sum() == 1
    row = df.set_index("id").loc["latency/fg"]
    assert row.value == pytest.approx(0.8) and row.ratio == pytest.approx(8.0) and row.met == "yes"
    assert not list(tmp_path.glob(".bench.csv.*"))  # written atomically, nothing left behind


def test_bench_command_default_path_and_failures(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "res"))

    def failing(json_path, junit_path, **kw):
        json_path.write_text(json.dumps(REPORT))
        junit_path.write_text(JUNIT)
        return 1

    monkeypatch.setattr(bench, "run_pytest", failing)
    result = CliRunner().invoke(app, ["bench"])
    assert result.exit_code == 1 and (tmp_path / "res" / "bench.csv").exists()
    monkeypatch.setattr(bench, "run_pytest", lambda *a, **kw: 4)  # no JSON at all
    result = CliRunner().invoke(app, ["bench"])
    assert result.exit_code == 2 and "wrote no results" in result.output
