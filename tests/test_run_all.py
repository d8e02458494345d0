"""`fgbench run --all` on the smoke profile: every stage, then the leaderboard (slow: CI runs it)."""

import pandas as pd
import pytest
from typer.testing import CliRunner

from fgbench.cli import app


@pytest.mark.slow
def test_run_all_smoke_writes_every_table_and_the_leaderboard(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results"))
    result = CliRunner().invoke(app, ["run", "--all", "--profile", "smoke", "--modality", "low_dim", "--workers", "2"])
    assert result.exit_code == 0, result.output
    out = tmp_path / "results" / "smoke"
    for table in ("detection", "timing", "restart", "ablation"):
        assert not pd.read_csv(out / f"{table}.csv").empty, table
    board = (out / "leaderboard.md").read_text()
    for section in ("## Detection", "## FailGuard ablations", "## Restart", "## Timing", "## Provenance"):
        assert section in board
    again = CliRunner().invoke(app, ["run", "--all", "--profile", "smoke", "--modality", "low_dim", "--workers", "2"])
    assert again.exit_code == 0
    assert "low_dim: failguard seed 0" not in again.output and "low_dim: restart mahalanobis seed 0" not in again.output
