"""The artifact cache: content-addressed paths, `fgbench cache ls` and `fgbench cache gc`."""

import os
import time

from typer.testing import CliRunner

from fgbench import cache
from fgbench.cli import app


def test_artifact_paths_change_with_any_input(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path))
    a = cache.artifact_path("rollouts", "lift", {"n": 1})
    assert a == cache.artifact_path("rollouts", "lift", {"n": 1}) and a.parent == tmp_path / "rollouts"
    assert a != cache.artifact_path("rollouts", "lift", {"n": 2})
    assert a != cache.artifact_path("policies", "lift", {"n": 1})


def _populate(root):
    (root / "rollouts").mkdir(parents=True)
    fresh = root / "rollouts" / "lift-aaaa.hdf5"
    fresh.write_bytes(b"x" * 2048)
    old = root / "rollouts" / "lift-bbbb.hdf5"
    old.write_bytes(b"y" * 10)
    week_ago = time.time() - 7 * 86400
    os.utime(old, (week_ago, week_ago))
    partial = root / "rollouts" / ".lift-cccc.hdf5.abc.partial"
    partial.write_bytes(b"z")
    return fresh, old, partial


def test_gc_removes_unfinished_writes_and_optionally_old_artifacts(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path))
    fresh, old, partial = _populate(tmp_path)
    assert {e["name"] for e in cache.gc(dry_run=True)} == {partial.name} and partial.exists()
    assert {e["name"] for e in cache.gc()} == {partial.name} and not partial.exists() and old.exists()
    assert {e["name"] for e in cache.gc(older_than_days=3)} == {old.name}
    assert fresh.exists() and not old.exists()


def test_cache_commands(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path))
    _populate(tmp_path)
    runner = CliRunner()
    result = runner.invoke(app, ["cache", "ls"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and "rollouts" in result.output and "│ 3 " in result.output
    result = runner.invoke(app, ["cache", "gc", "--older-than", "3"])
    assert result.exit_code == 0 and "deleted 2 artifact(s)" in result.output
    assert [e["name"] for e in cache.entries()] == ["lift-aaaa.hdf5"]
