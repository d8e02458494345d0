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
