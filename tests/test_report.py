"""`fgbench report`: figures from cached score files, rollouts and fitted FailGuards; an HTML page
checked in a real headless browser."""

import re
import shutil
import subprocess
from dataclasses import replace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fgbench import cache
from fgbench.cli import app
from fgbench.errors import FgbenchError
from fgbench.hdf5io import Episode, write_dataset
from fgbench.profile import PROFILES
from fgbench.baselines.failguard.figures import noise_negatives
from fgbench.report import build_report
from fgbench.report.inputs import detector_pickle, find_rollout_file
from fgbench.results import results_dir, upsert_rows

TINY = {"hidden_dim": 16, "layers": 1, "heads": 2, "ffn_dim": 32, "window": 8, "steps": 20, "eval_every": 10,
        "batch_size": 16}
DETECTORS = ["failguard", "mahalanobis", "episode_length", "random", "anomalyclip"]
FIGURES = ["roc_pr_lift_low_dim.png", "scores_lift_low_dim.png", "tsne_lift_low_dim.png",
           "noise_shell_lift_low_dim.png"]


def _episodes(n, fail_every, seed, length=30, dim=6):
    """Random-walk [h, a] features; failures jump by +3 halfway (as conftest's synthetic_sets)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        fail = bool(fail_every) and i % fail_every == 0
        f = np.cumsum(rng.normal(0, 0.1, (length, dim)), 0)
        if fail:
            f[length // 2:] += 3.0
        out.append(Episode(obs={"object": f[:, :4]}, actions=f[:, 4:], rewards=np.zeros(length),
                           dones=np.eye(length)[-1].astype(int), states=np.zeros((length, 1)),
                           extra={"features": f.astype(np.float32)},
                           attrs={"seed": seed + i, "success": not fail, "condition": "in_domain",
                                  "variant": "in_domain", "action_dim": 2}))
    return out


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A cache and a results directory as `fgbench run --task lift --profile smoke` would leave them,
    on synthetic rollouts: rollout files, a fitted tiny FailGuard, score files, detection.csv."""
    from fgbench.protocols.detection import RESULT_KEY, RolloutSets, calibrated_detector, evaluate
    from fgbench.data import load_rollouts

    root = tmp_path_factory.mktemp("report")
    dirs = {"FGBENCH_CACHE": str(root / "cache"), "FGBENCH_RESULTS": str(root / "results")}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in dirs.items():
            mp.setenv(k, v)
        files, loaded = {}, {}
        for key, (n, fail_every, seed) in {"train": (12, 4, 10_000), "calib": (20, 0, 20_000),
                                           "test/in_domain": (24, 2, 30_000)}.items():
            path = cache.cache_root() / "rollouts" / f"lift-low_dim-in_domain-{key.replace('/', '-')}.hdf5"
            write_dataset(path, _episodes(n, fail_every, seed), {"env_name": "Lift", "type": 1, "env_kwargs": {}})
            files[key], loaded[key] = cache.file_hash(path), load_rollouts(path, with_frames=False)
        files["policy"] = "synthetic-policy"
        sets = RolloutSets(loaded["train"], loaded["calib"], loaded["test/in_domain"], files)
        smoke = PROFILES.get("smoke")
        profile = replace(smoke, detector_config={**smoke.detector_config, "failguard": TINY})
        rows = [r for d in DETECTORS for r in evaluate(d, 0, sets, profile, "lift", "low_dim")]
        rows += evaluate("mahalanobis", 1, sets, profile, "lift", "low_dim")
        upsert_rows(results_dir() / "smoke" / "detection.csv", rows, key=RESULT_KEY)
        fitted = calibrated_detector("failguard", 0, sets, profile, "lift", "low_dim")
        yield {"dirs": dirs, "sets": sets, "profile": profile, "fitted": fitted, "root": root}


@pytest.fixture
def env(built, monkeypatch):
    for k, v in built["dirs"].items():
        monkeypatch.setenv(k, v)
    return built


@pytest.fixture(scope="module")
def report(built):
    with pytest.MonkeyPatch.context() as mp:
        for k, v in built["dirs"].items():
            mp.setenv(k, v)
        result = CliRunner().invoke(app, ["report", "--profile", "smoke"], env={"COLUMNS": "200"})
        assert result.exit_code == 0, result.output
        return results_dir() / "smoke" / "report"


def test_report_draws_every_figure_from_the_cache(report):
    import matplotlib.image as mpimg

    for name in FIGURES:
        path = report / name
        assert path.exists(), name
        assert path.stat().st_size > 10_000, name  # a real plot, not an empty canvas
        image = mpimg.imread(path)
        assert image.shape[0] > 300 and image.shape[1] > 600
        assert image[..., :3].std() > 0.05  # not one flat colour
    page = (report / "index.html").read_text()
    for name in FIGURES:
        assert f'src="{name}"' in page
    assert "Not drawn" not in page
    assert "<table>" in page and "Overview: test-set AUROC, pooled" in page  # the leaderboard's tables
    assert "mahalanobis" in page and "episode_length" in page
    assert "anomalyclip" in page and "did not run" in page  # its not-run reason is shown, not a curve


def test_report_page_loads_in_headless_chromium(report, tmp_path):
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.fail("chromium is not installed: run scripts/setup.sh (as root it installs the Debian package "
                    "`chromium`), or `apt-get install -y chromium`")
    dom = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'profile'}",
         "--virtual-time-budget=5000", "--dump-dom", (report / "index.html").resolve().as_uri()],
        capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body[^>]*>", dom.stdout)
    assert body, dom.stdout[:2000]
    total = re.search(r'data-images-total="(\d+)"', body.group(0))
    loaded = re.search(r'data-images-loaded="(\d+)"', body.group(0))
    assert total and loaded, body.group(0)
    assert int(total.group(1)) >= len(FIGURES)
    assert int(loaded.group(1)) == int(total.group(1)), "an image did not load in the browser"
    assert dom.stdout.count("<table>") >= 2 and "lift / low_dim" in dom.stdout


def test_the_report_finds_the_fit_and_files_the_protocol_cached(env):
    sets, profile, fitted = env["sets"], env["profile"], env["fitted"]
    assert detector_pickle("lift", "low_dim", "failguard", 0, sets.files, TINY, profile.alpha) == fitted.path
    assert find_rollout_file("lift", "low_dim", sets.files["train"]).name == "lift-low_dim-in_domain-train.hdf5"
    assert find_rollout_file("lift", "low_dim", "0000000000000000") is None


def test_missing_inputs_skip_figures_and_say_which_command_makes_them(env, tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "empty-cache"))
    rep = build_report("smoke", out=tmp_path / "out", log=lambda m: None)
    assert rep.drawn == [] and len(rep.missing) == 3  # the two curve figures and failguard's (one entry)
    assert "the fitted failguard (seed 0) of these rollouts is not in the cache" in rep.missing[-1].missing
    page = (tmp_path / "out" / "index.html").read_text()
    assert page.count("Not drawn") == 3 and "<img" not in page
    assert "fgbench run --task lift --modality low_dim --detector failguard --profile smoke" in page
    assert "<table>" in page  # the tables need no cache


def test_a_detector_without_its_score_file_is_left_out_and_named(env, tmp_path, monkeypatch):
    shutil.copytree(env["dirs"]["FGBENCH_CACHE"], tmp_path / "cache")
    for p in (tmp_path / "cache" / "scores").glob("lift-low_dim-random-*.npz"):
        p.unlink()
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    rep = build_report("smoke", out=tmp_path / "out", log=lambda m: None)
    roc = rep.figures["lift / low_dim"][0]
    assert roc.file and any(n.startswith("`random` left out") for n in roc.notes)
    assert "--detector random --profile smoke --force" in (tmp_path / "out" / "index.html").read_text()


def test_no_detection_results_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "nothing"))
    with pytest.raises(FgbenchError, match=r"detection\.csv does not exist.*fgbench run --all --profile default"):
        build_report("default", log=lambda m: None)
    result = CliRunner().invoke(app, ["report"], env={"COLUMNS": "300"})
    assert result.exit_code == 2 and "fgbench run" in result.output


def test_embeddings_are_those_of_the_windows_failguard_scores(env):
    det, rollout = env["fitted"].detector, env["sets"].test[1]
    e, scores = det.embeddings(rollout)
    assert e.shape == (len(rollout), TINY["hidden_dim"])
    np.testing.assert_array_equal(scores, det.score(rollout))
    det.reset()  # the last window's embedding is the streaming one
    for t in range(len(rollout)):
        det.step(rollout.frame(t))
    with torch.no_grad():
        x = torch.as_tensor(np.stack(det._window))[None]
        last_e, _ = det.net(x, torch.tensor([len(det._window) - 1]))
    np.testing.assert_allclose(e[-1], last_e[0].numpy(), atol=1e-5)


def test_noise_negatives_use_failguards_trajectory_noise(env):
    successes = [r for r in env["sets"].train if r.success]
    pos, neg = noise_negatives(successes, {**TINY, "negatives_per_positive": 50}, which=0, seed=0)
    assert pos.shape == (len(successes[0]), 6) and neg.shape == (len(successes[0]), 50, 6)
    sigma = pos.std(0)  # the trajectory's own per-dimension spread (standardised)
    ratio = (neg - pos[:, None]).reshape(-1, 6).std(0) / sigma
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio
