"""The run log: each stage's start and end with seconds, failures marked, nothing without a file."""

import pytest

from fgbench import runlog


def test_stages_are_logged_with_their_seconds_and_failures_marked(tmp_path):
    path = runlog.open_log(tmp_path / "logs", "fgbench run --all")
    try:
        with runlog.stage("rollouts lift/low_dim"):
            pass
        with pytest.raises(ValueError), runlog.stage("train policy lift/low_dim"):
            raise ValueError("bad demos")
    finally:
        runlog.close_log(path)
    with runlog.stage("after closing"):  # no file open: goes nowhere
        pass
    lines = path.read_text().splitlines()
    assert lines[0].endswith("command: fgbench run --all")
    assert lines[1].endswith("start rollouts lift/low_dim")
    assert "done  rollouts lift/low_dim (" in lines[2] and lines[2].endswith(" s)")
    assert "FAILED train policy lift/low_dim after" in lines[4] and lines[4].endswith("bad demos")
    assert len(lines) == 5 and not runlog.logger.handlers


def test_protocol_commands_write_a_run_log_even_when_they_fail(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from fgbench.cli import app

    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path))
    for command in ("timing", "restart", "ablate"):
        result = CliRunner().invoke(app, [command, "--task", "no_such_task"])
        assert result.exit_code == 2 and "no_such_task" in result.output
    logs = sorted((tmp_path / "default" / "logs").glob("run-*.log"))
    assert len(logs) == 3 and all("finished after" in p.read_text() for p in logs)
    assert not runlog.logger.handlers  # each command closed its log
