"""Rollout bundles (fgbench/bundle.py): export -> import into an empty cache -> run without a
simulator gives the bundling run's rows; every damaged or foreign file is refused in one line and
leaves the cache as it was."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import pandas as pd
import pytest
from typer.testing import CliRunner

from fgbench import bundle as B
from fgbench.cli import app
from fgbench.profile import PROFILES

DETECTORS = ["mahalanobis", "knn", "pca_kmeans", "episode_length"]  # deterministic fits


def _profile():
    return PROFILES.get("smoke").with_overrides(name="bundletest", policy_seeds=1, detectors=tuple(DETECTORS),
                                                detector_seeds=1)


def _values(results: Path) -> pd.Series:
    df = pd.read_csv(results / "bundletest" / "detection.csv")
    df = df[df.metric.isin(["auroc", "auprc", "threshold", "fpr_at_tau", "tpr_at_tau", "n_fail", "n_success"])]
    return df.set_index(["detector", "seed", "pool", "metric"]).value.sort_index()


@pytest.fixture(scope="module")
def bundled(tmp_path_factory):
    """One smoke-sized lift/low_dim cell scored and bundled in its own cache; (bundle folder, results)."""
    from fgbench import grid

    root = tmp_path_factory.mktemp("bundle-maker")
    env = {"FGBENCH_CACHE": str(root / "cache"), "FGBENCH_RESULTS": str(root / "results")}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        profile = _profile()
        grid.run(grid.plan(profile, [("lift", "low_dim")]), profile, workers=2, log=lambda *_: None)
        B.export_bundles(profile, [("lift", "low_dim")], root / "bundle", workers=2, log=lambda *_: None)
    finally:
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    return root / "bundle", root / "results"


def test_shipped_policies_spare_demos_and_training_unless_retrain(bundled, tmp_path, monkeypatch):
    from fgbench.protocols.common import policy_for

    folder, _ = bundled
    monkeypatch.setenv("FGBENCH_CACHE", str(folder.parent / "cache"))  # where the policy was trained
    index = B.ship_policies(_profile(), [("lift", "low_dim")], tmp_path / "policies", log=lambda *_: None)
    (entry,) = json.loads(index.read_text())["policies"]
    monkeypatch.setattr(B, "SHIPPED", tmp_path / "policies")
    again = B.ship_policies(_profile(), [("lift", "low_dim")], tmp_path / "policies", log=lambda *_: None)
    assert json.loads(again.read_text())["policies"] == [entry]  # shipping twice: the shipped file is the policy
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))  # a fresh clone's empty cache
    assert policy_for("lift", "low_dim", _profile()) == tmp_path / "policies" / entry["file"]
    assert not (tmp_path / "cache" / "demos").exists()
    monkeypatch.setenv(B.RETRAIN, "1")
    monkeypatch.setenv(B.NO_SIM, "1")  # so that the retraining it asks for stops at once
    with pytest.raises(B.FgbenchError, match="forbids training"):
        policy_for("lift", "low_dim", _profile())


def _snapshot(cache: Path) -> dict:
    return {str(p.relative_to(cache)): p.stat().st_mtime_ns for p in cache.rglob("*")} if cache.exists() else {}


def test_a_bundle_scores_the_same_rows_without_a_simulator(bundled, tmp_path, monkeypatch):
    folder, made = bundled
    (file,) = folder.glob(f"*{B.SUFFIX}")
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results"))
    monkeypatch.setenv(B.NO_SIM, "0")  # restored after the test: `run --bundle` sets it for its process
    result = CliRunner().invoke(app, ["run", "--bundle", str(folder), "--workers", "1"])
    assert result.exit_code == 0, result.output
    expected = _values(made)
    assert len(expected) > 20 and set(expected.index.get_level_values("detector")) == set(DETECTORS)
    pd.testing.assert_series_equal(_values(tmp_path / "results"), expected)
    # nothing was simulated or trained: no demos, and every rollout file came from the bundle
    cache = tmp_path / "cache"
    assert not (cache / "demos").exists()
    with h5py.File(file, "r") as f:
        manifest = json.loads(f.attrs["manifest"])
    assert {p.relative_to(cache).as_posix() for p in (cache / "rollouts").glob("*.hdf5")} == \
        {m["name"] for m in manifest["members"] if m["role"] == "rollouts"}
    rows = pd.read_csv(tmp_path / "results" / "bundletest" / "detection.csv")
    assert set(rows.bundle) == {B.bundle_id(file)}
    board = tmp_path / "leaderboard.md"
    made_board = CliRunner().invoke(app, ["leaderboard", "--profile", "bundletest", "--out", str(board)])
    assert made_board.exit_code == 0, made_board.output
    assert f"- lift/low_dim: `{B.bundle_id(file)}`" in board.read_text()  # the tables cite their bundle
    # the bundle's readable index says what each rollout file holds
    with h5py.File(file, "r") as f:
        train = f["rollouts/policy_0/train"]
        assert len(train["seed"]) == _profile().train_rollouts and set(train["length"][()]) == {80}


def test_a_run_on_a_bundle_refuses_to_simulate_or_train_what_it_lacks(bundled, tmp_path, monkeypatch):
    """Rollouts of another size, or a policy of another config, are errors, not a simulation."""
    from fgbench.protocols.common import collect_sets

    folder, _ = bundled
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    B.import_bundles(folder, log=lambda *_: None)
    monkeypatch.setenv(B.NO_SIM, "1")
    with pytest.raises(B.FgbenchError, match="forbids simulating"):
        collect_sets("lift", "low_dim", _profile().with_overrides(test_rollouts=5), workers=1)
    with pytest.raises(B.FgbenchError, match="forbids training"):
        collect_sets("lift", "low_dim", _profile().with_overrides(policy_config={"low_dim": {"steps": 7}}), workers=1)


def _corrupt(src: Path, dst: Path, how: str) -> None:
    data = src.read_bytes()
    if how == "truncated":
        dst.write_bytes(data[: len(data) // 2])
        return
    dst.write_bytes(data)
    with h5py.File(dst, "r+") as f:
        if how == "member":
            member = f["members/1"]
            values = member[()]
            values[len(values) // 2] ^= 0xFF
            member[...] = values
        elif how == "manifest":
            manifest = json.loads(f.attrs["manifest"])
            manifest["members"][1]["sha256"] = "0" * 64
            f.attrs["manifest"] = json.dumps(manifest, sort_keys=True)
        elif how == "version":
            f.attrs["fgbench_bundle"] = B.BUNDLE_VERSION + 1
        elif how == "keys":  # a consistent manifest whose cache names this fgbench would not use
            manifest = json.loads(f.attrs["manifest"])
            member = next(m for m in manifest["members"] if m["role"] == "rollouts")
            member["name"] = member["name"].replace("rollouts/", "rollouts/old-")
            text = json.dumps(manifest, sort_keys=True)
            f.attrs["manifest"], f.attrs["manifest_sha256"] = text, B._sha256(text.encode())
        elif how == "foreign":
            del f.attrs["fgbench_bundle"]


@pytest.mark.parametrize("how, message", [
    ("truncated", "truncated or damaged"), ("member", "does not match its sha256"),
    ("manifest", "manifest does not match its hash"), ("version", "bundle version"),
    ("keys", "cache keys differ"), ("foreign", "not an fgbench bundle")])
def test_a_damaged_or_foreign_bundle_is_refused_and_the_cache_left_as_it_was(bundled, tmp_path, monkeypatch, how,
                                                                             message):
    folder, _ = bundled
    (good,) = folder.glob(f"*{B.SUFFIX}")
    cache = tmp_path / "cache"
    monkeypatch.setenv("FGBENCH_CACHE", str(cache))
    bad_folder = tmp_path / "bad"
    bad_folder.mkdir()
    # a good file beside the bad one: it must not be imported either
    (bad_folder / f"a-good{B.SUFFIX}").write_bytes(good.read_bytes())
    _corrupt(good, bad_folder / f"z-bad{B.SUFFIX}", how)
    before = _snapshot(cache)
    result = CliRunner().invoke(app, ["bundle", "import", str(bad_folder)], env={"COLUMNS": "300"})
    assert result.exit_code == 2 and message in result.output, result.output
    assert len([line for line in result.output.splitlines() if line.strip()]) == 1
    assert _snapshot(cache) == before
