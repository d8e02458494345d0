"""Protocol validity: disturbances, fixed-length rollouts, pools, the insufficient flag, sanity detectors."""

import json

import numpy as np
import pandas as pd
import pytest

from fgbench import metrics as M
from fgbench.data import Rollout
from fgbench.detector import get_detector
from fgbench.envs import make_env
from fgbench.protocols.detection import MIN_CLASS_COUNT, _pools
from fgbench.taskspec import DisturbanceSpec


def test_displacement_moves_the_object_and_refreshes_observations():
    with make_env("lift") as env:
        obs = env.reset(3)
        before = env.raw_obs["cube_pos"].copy()
        fresh = env.displace(DisturbanceSpec("push", "displace", 0, joint="cube_joint0", offset=(0.0, 0.05, 0.0)))
        np.testing.assert_allclose(env.raw_obs["cube_pos"], before + [0, 0.05, 0], atol=1e-9)
        np.testing.assert_allclose(fresh["object"][:3], before + [0, 0.05, 0], atol=1e-9)  # not stale
        assert not np.allclose(fresh["object"][:3], obs["object"][:3])
        np.testing.assert_array_equal(env.env.sim.data.get_joint_qvel("cube_joint0"), np.zeros(6))


@pytest.fixture(scope="module")
def disturbed(tmp_path_factory):
    """Two short rollouts each of in-domain, displaced and noisy Lift, from a tiny policy."""
    from fgbench.demos import DemoConfig, generate_demos, load_demos
    from fgbench.pipeline import policy_config
    from fgbench.policy import train_policy
    from fgbench.data import load_rollouts
    from fgbench.rollout import CollectConfig, collect

    tmp = tmp_path_factory.mktemp("disturbed")
    demos, _ = generate_demos(DemoConfig("lift", n=3), workers=1, out=tmp / "demos.hdf5")
    keys = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]
    policy = train_policy(policy_config("lift", "low_dim", steps=100, batch_size=64),
                          load_demos(demos, keys), []).policy.save(tmp / "p.pt")
    out = {}
    for disturbance in (None, "displace_object", "action_noise"):
        cfg = CollectConfig("lift", n=2, seed=5, horizon=40, record_frames=False, disturbance=disturbance)
        out[disturbance] = load_rollouts(collect(policy, cfg, workers=1, out=tmp / f"{disturbance}.hdf5"))
    return out


def test_disturbances_are_recorded_and_applied_at_their_step(disturbed):
    clean, moved, noisy = disturbed[None], disturbed["displace_object"], disturbed["action_noise"]
    for r in moved:
        assert r.condition == "in_domain+displace_object" and r.disturbance_start == 25
    for a, b in zip(clean, moved):  # same seed: identical until the jump, then the cube is 5 cm away
        np.testing.assert_array_equal(a.obs["object"][:25], b.obs["object"][:25])
        np.testing.assert_allclose(b.obs["object"][25, 1] - a.obs["object"][25, 1], 0.05, atol=0.01)
    for a, b in zip(clean, noisy):  # noise starts at step 15: features identical before, differ after
        assert noisy[0].disturbance_start == 15
        np.testing.assert_array_equal(a.features[:16], b.features[:16])
        assert not np.array_equal(a.features[16:35], b.features[16:35])


def test_fixed_length_rollouts_keep_the_first_success_time(disturbed):
    for r in disturbed[None]:
        assert len(r) == 40  # ran to the horizon
        if r.success:
            assert 0 <= r.first_success_step < 40


def _synthetic(lengths_fail, lengths_ok, seed=0):
    rng = np.random.default_rng(seed)
    make = lambda n, ok: Rollout(features=rng.normal(size=(n, 3)), success=ok, condition="in_domain")  # noqa
    return [make(n, False) for n in lengths_fail] + [make(n, True) for n in lengths_ok]


def _auroc(detector, rollouts):
    det = get_detector(detector)(seed=0)
    det.fit([r for r in rollouts if r.success])
    labels = [0 if r.success else 1 for r in rollouts]
    return M.auroc(labels, M.trajectory_scores([det.score(r) for r in rollouts])).value


def test_episode_length_wins_when_only_length_differs_and_is_chance_at_fixed_length():
    stop_at_success = _synthetic([200] * 25, list(range(40, 90, 2)))
    assert _auroc("episode_length", stop_at_success) == 1.0
    fixed = _synthetic([200] * 25, [200] * 25)
    assert _auroc("episode_length", fixed) == pytest.approx(0.5)
    assert abs(_auroc("random", fixed) - 0.5) < 0.2


def test_pools_and_the_insufficient_flag():
    def r(cond, ok):
        return Rollout(features=np.zeros((2, 1)), success=ok, condition=cond)

    test = [r("in_domain", True)] * 3 + [r("in_domain", False)] + [r("ood_x", False)] * 2 + [r("ood_x", True)]
    pools = _pools(test)
    assert set(pools) == {"pooled", "in_domain_within", "ood_x_vs_in_domain", "ood_x_within"}
    assert list(pools["ood_x_vs_in_domain"]) == [0, 1, 2, 4, 5]  # ood failures + in-domain successes
    assert list(pools["ood_x_within"]) == [4, 5, 6]
    assert MIN_CLASS_COUNT == 20


@pytest.fixture
def two_torch_threads():
    """The smoke profile's tiny policies succeed or fail by the floats of their training, which
    depend on torch's thread count (OMP_NUM_THREADS=1 made policy 1 succeed 0/8 train rollouts):
    pin the count these expectations hold for, whatever the machine or the environment says."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_smoke_run_end_to_end(tmp_path, monkeypatch, two_torch_threads):
    """`fgbench run --task lift --profile smoke` from an empty cache writes every metric row."""
    from typer.testing import CliRunner

    from fgbench.cli import app

    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results"))
    result = CliRunner().invoke(app, ["run", "--task", "lift", "--profile", "smoke", "--workers", "1"],
                                env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    # the fits are queued before the test rollouts (anomalyclip, without weights, has none); then every evaluation
    assert "fitting 9 detector x seed pairs" in result.output and "evaluating 10 detector x seed pairs" in result.output
    # the run log says where the time went: policy training, each rollout set, the fits
    (log,) = (tmp_path / "results" / "smoke" / "logs").glob("run-*.log")
    logged = log.read_text()
    assert "done  train policy lift/low_dim" in logged and "done  detection lift/low_dim (" in logged
    assert "fitting 9 detector x seed pairs" in logged and "finished after" in logged
    df = pd.read_csv(tmp_path / "results" / "smoke" / "detection.csv")
    ran = {"failguard", "failguard_plus", "deep_svdd", "lstm_ed", "simplenet", "mahalanobis", "knn", "episode_length", "random"}
    assert set(df.detector) == ran | {"anomalyclip"}
    pooled = df[(df.pool == "pooled") & (df.metric == "auroc")]
    # the smoke profile's two policies: one row per detector that ran and policy, each policy its own rollouts
    assert set(pooled.detector) == ran and sorted(pooled.policy_seed.value_counts()) == [len(ran)] * 2
    policies = {p: {json.loads(f)["policy"] for f in g.rollout_files} for p, g in df.groupby("policy_seed")}
    assert all(len(h) == 1 for h in policies.values()) and policies[0] != policies[1]
    assert "done  detection lift/low_dim policy 1 (" in logged
    not_run = df[df.metric == "not_run"]
    assert list(not_run.detector) == ["anomalyclip"] * 2 and not_run.reason.str.contains("weights missing").all()
    assert {"git_commit", "torch", "robosuite", "rollout_files", "detector_config"} <= set(df.columns)
    assert df[df.metric == "insufficient"].empty and df.insufficient.dropna().astype(bool).any()  # smoke is tiny
    conds = {p.replace("_within", "") for p in df.pool if p.endswith("_within")}
    assert {"in_domain", "ood_far_position", "in_domain+action_noise", "in_domain+displace_object"} <= conds
    # variants that add only appearance to an earlier condition: copies of its rollouts for low_dim
    skipped = df[df.metric == "condition_skipped"].drop_duplicates("pool").set_index("pool").reason
    assert set(skipped.index) == {"ood_material_within", "ood_texture_within", "ood_all_within"}
    assert "in_domain only in appearance" in skipped["ood_texture_within"]
    assert "ood_position only in appearance" in skipped["ood_all_within"]
    assert not {"ood_texture_within", "ood_all_within"} & set(df[df.metric == "auroc"].pool)
    # every undefined metric says why
    undefined = df[df.value.isna() & (df.metric != "not_run")]
    assert undefined.reason.notna().all() and (undefined.reason.astype(str).str.len() > 0).all()
    # a second run reuses every cached stage and evaluation
    again = CliRunner().invoke(app, ["run", "--task", "lift", "--profile", "smoke", "--workers", "1"])
    assert again.exit_code == 0 and "fitting" not in again.output
    # refitting the torch detectors in two worker processes gives the very same numbers (one torch
    # thread per fit wherever it runs)
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results_workers2"))
    refit = CliRunner().invoke(app, ["run", "--task", "lift", "--profile", "smoke", "--workers", "2", "--force",
                                     "-d", "failguard", "-d", "lstm_ed"])
    assert refit.exit_code == 0 and "evaluating 2 detector x seed pairs" in refit.output, refit.output
    df2 = pd.read_csv(tmp_path / "results_workers2" / "smoke" / "detection.csv")
    key = ["policy_seed", "detector", "pool", "metric"]
    values = lambda d: d[d.metric.isin(["auroc", "auprc", "threshold"])].set_index(key).value.sort_index()  # noqa: E731
    pd.testing.assert_series_equal(values(df2), values(df[df.detector.isin(["failguard", "lstm_ed"])]))
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results"))
    # the leaderboard is regenerated from those results alone
    board = tmp_path / "leaderboard.md"
    result = CliRunner().invoke(app, ["leaderboard", "--profile", "smoke", "--out", str(board)])
    assert result.exit_code == 0, result.output
    text = board.read_text()
    assert "### lift / low_dim" in text and "insufficient" in text
    assert df.git_commit.iloc[0] in text  # provenance of every row is shown
    # two policies, one detector seed: each score is the mean over the policies ± their std
    assert "Each cell has up to 2 policies" in text and "Pooled test sets of 2 policies" in text
    knn = pooled[pooled.detector == "knn"].value
    overview = next(line for line in text.splitlines() if line.startswith("| knn |"))
    assert f"{knn.mean():.3f} ± {knn.std():.3f}" in overview


def test_fit_version_ignores_protocol_edits_that_code_version_sees(monkeypatch):
    """Cached fits survive a change to scoring/metrics code; cached evaluations do not."""
    from pathlib import Path

    from fgbench.protocols import detection as D

    fit, code = D.fit_version("mahalanobis"), D.code_version("mahalanobis")
    assert fit != D.fit_version("failguard") and code != fit  # knn shares mahalanobis's module
    real_read = Path.read_text
    edited = lambda self, *a, **k: real_read(self, *a, **k) + ("\n# edit" if self.name == "detection.py" else "")  # noqa
    monkeypatch.setattr(Path, "read_text", edited)
    assert D.fit_version("mahalanobis") == fit  # fit code is read function by function, not the file
    assert D.code_version("mahalanobis") != code


def test_fit_version_sees_the_helper_modules_a_detector_imports(monkeypatch):
    """An edit to baselines/_features.py (deep_svdd's input handling) or _vision.py (anomalyclip's
    image pipeline) must invalidate the fits that use them, and only those."""
    from pathlib import Path

    from fgbench.protocols import common as D

    before = {d: D.fit_version(d) for d in ("deep_svdd", "anomalyclip", "random")}
    real_read = Path.read_text
    for helper, user in (("_features.py", "deep_svdd"), ("_vision.py", "anomalyclip")):
        edited = lambda self, *a, helper=helper, **k: real_read(self, *a, **k) + ("\n# edit" if self.name == helper else "")  # noqa
        monkeypatch.setattr(Path, "read_text", edited)
        assert D.fit_version(user) != before[user]
        assert D.fit_version("random") == before["random"]  # sanity.py imports neither
        monkeypatch.setattr(Path, "read_text", real_read)


def test_batch_stop_grows_a_test_set_only_while_the_floor_is_within_the_cap():
    from fgbench.protocols.common import batch_stop

    assert batch_stop(3, 27, None).startswith("fixed size")  # no test_cap: one batch, as before
    assert batch_stop(20, 40, 150) == "both classes reached 20"
    assert batch_stop(12, 138, 150) == "the cap of 150 rollouts reached"
    assert "one class" in batch_stop(0, 30, 150) and "succeeded" in batch_stop(0, 30, 150)
    assert "failed" in batch_stop(30, 0, 150)
    # 2 failures in 30: even 3 would need 200 rollouts for 20; 4 in 30 needs 120 at 5 (optimistic)
    assert "beyond the cap" in batch_stop(2, 28, 150) and "about 300 rollouts" in batch_stop(2, 28, 150)
    assert batch_stop(4, 26, 150) is None
    assert batch_stop(25, 5, 150) is None  # the rarer class may be the successes
    assert batch_stop(20, 10, 150) is None  # one class at the floor is not enough


def test_adaptive_test_sets_grow_in_contiguous_seeded_batches_and_say_why_they_stopped(monkeypatch):
    """With a test_cap, each condition gets more seeded batches exactly while batch_stop says so; the
    first batch is the fixed-size set's (same cache entry), the seeds run on without a gap, a second
    call collects nothing; the pooled pool keeps each condition's first batch, its within pool every
    batch, and detection rows record each condition's seeds, counts and stop."""
    from fgbench import cache
    from fgbench.profile import PROFILES
    from fgbench.protocols import common
    from fgbench.protocols.detection import evaluate

    monkeypatch.setattr(common, "MIN_CLASS_COUNT", 3)  # with batches of 4, any mixed first batch grows
    fixed = PROFILES.get("smoke").with_overrides(policy_seeds=1)
    adaptive = fixed.with_overrides(test_cap=8)
    sets = common.collect_sets("lift", "low_dim", adaptive, workers=2)
    plan, _ = common.rollout_plan("lift", "low_dim", fixed)
    assert set(sets.test_sets) == {k.removeprefix("test/") for k in plan if k.startswith("test/")}
    for condition, record in sets.test_sets.items():
        mine = [r for r in sets.test if r.condition == condition]
        assert [r.seed for r in mine] == list(range(record.first_seed, record.first_seed + record.rollouts))
        assert record.first_seed == plan[f"test/{condition}"].seed and record.rollouts <= 8
        assert sum(not r.success for r in mine) == record.failures
        outcomes = [r.success for r in mine]
        for k in range(1, record.batches):  # after each earlier batch the rule asked for another
            seen = outcomes[:4 * k]
            assert common.batch_stop(seen.count(False), seen.count(True), 8) is None
        assert record.stop == common.batch_stop(record.failures, record.successes, 8)
        assert sets.files[f"test/{condition}"] == common.collect_sets("lift", "low_dim", fixed, workers=1).files[
            f"test/{condition}"]  # batch 0 is the fixed-size set
    assert any(r.batches > 1 for r in sets.test_sets.values()), "no condition grew: the test proves nothing"
    before = sorted(p.name for p in (cache.cache_root() / "rollouts").glob("*.hdf5"))
    again = common.collect_sets("lift", "low_dim", adaptive, workers=1)
    assert again.files == sets.files and again.test_sets == sets.test_sets
    assert sorted(p.name for p in (cache.cache_root() / "rollouts").glob("*.hdf5")) == before
    all_rows = evaluate("episode_length", 0, sets, adaptive, "lift", "low_dim")
    pooled = next(r for r in all_rows if r["pool"] == "pooled" and r["metric"] == "auroc")
    assert pooled["n_fail"] + pooled["n_success"] == 4 * len(sets.test_sets)  # each condition's first batch
    grown = next(c for c, t in sets.test_sets.items() if t.batches > 1)
    within = next(r for r in all_rows if r["pool"] == f"{grown}_within" and r["metric"] == "auroc")
    assert within["n_fail"] + within["n_success"] == sets.test_sets[grown].rollouts  # every batch
    rows = [r for r in all_rows if r["metric"] == "test_rollouts"]
    assert {r["pool"]: r["value"] for r in rows} == {f"{c}_within": float(t.rollouts) for c, t in sets.test_sets.items()}
    assert all(r["reason"] == sets.test_sets[r["pool"].removesuffix("_within")].describe() for r in rows)


def test_calib_stop_grows_the_calibration_set_until_its_threshold_is_finite():
    from fgbench.protocols.common import calib_stop

    assert calib_stop(31, 9, 0.05, None).startswith("fixed size")  # no calib_cap: one batch, as before
    assert calib_stop(21, 19, 0.05, 160).startswith("19 successes: enough")  # 19 is the least at alpha 0.05
    assert calib_stop(31, 9, 0.05, 160) is None  # tool_hang's 9 of 40: another batch
    assert calib_stop(41, 18, 0.05, 160) is None
    assert calib_stop(142, 18, 0.05, 160).startswith("the cap of 160 rollouts reached with 18 successes")
    assert calib_stop(40, 0, 0.05, 160) == "no success in 40 rollouts"
    assert "beyond the cap" in calib_stop(38, 2, 0.05, 160)  # 19 would take ~380 rollouts
    assert calib_stop(36, 4, 0.05, 160) is None  # optimistic: 5 in 40 reaches 19 by 152
    assert calib_stop(39, 9, 0.1, 160).startswith("9 successes: enough")  # alpha 0.1 needs 9


def test_an_adaptive_calibration_set_grows_in_seeded_batches_and_keys_the_fits(monkeypatch):
    """With a calib_cap, the calibration rollouts get more seeded batches exactly while calib_stop
    says so; batch 0 is the fixed-size set's, the seeds run on without a gap, every batch keys the
    fitted detector, and the detection rows say how the set came to be. Without one, the files
    (hence every cached fit) are those of before."""
    from fgbench import metrics as M
    from fgbench.profile import PROFILES
    from fgbench.protocols import common
    from fgbench.protocols.detection import evaluate

    fixed = PROFILES.get("smoke").with_overrides(policy_seeds=1)
    before = common.collect_sets("lift", "low_dim", fixed, workers=2, include_test=False)
    assert [k for k in common.fit_inputs(before.files)] == ["train", "calib", "policy"]
    assert before.calib_set.batches == 1 and before.calib_set.stop.startswith("fixed size")
    first = sum(r.success for r in before.calib)
    assert first > 0, "the smoke policy succeeds in none of its calibration rollouts: the test proves nothing"
    adaptive = fixed.with_overrides(calib_cap=3 * fixed.calib_rollouts)
    monkeypatch.setattr(M, "min_calibration_successes", lambda alpha: first)  # one batch is enough
    assert common.collect_sets("lift", "low_dim", adaptive, workers=1, include_test=False).files == before.files
    monkeypatch.setattr(M, "min_calibration_successes", lambda alpha: first + 1)  # one batch is too few
    sets = common.collect_sets("lift", "low_dim", adaptive, workers=2)
    record = sets.calib_set
    assert record.batches > 1 and "calib#1" in sets.files and sets.files["calib"] == before.files["calib"]
    outcomes = [r.success for r in sets.calib]
    for k in range(1, record.batches):  # after each earlier batch the rule asked for another
        seen = outcomes[:fixed.calib_rollouts * k]
        assert common.calib_stop(seen.count(False), seen.count(True), adaptive.alpha, adaptive.calib_cap) is None
    assert [r.seed for r in sets.calib] == list(range(common.SEED_BASE["calib"],
                                                      common.SEED_BASE["calib"] + record.rollouts))
    assert record.successes == sum(r.success for r in sets.calib)
    assert record.stop == common.calib_stop(record.failures, record.successes, adaptive.alpha, adaptive.calib_cap)
    assert "calib#1" in common.fit_inputs(sets.files)
    path = common.detector_path("lift", "low_dim", "episode_length", 0, sets.files, {}, adaptive.alpha)
    assert path != common.detector_path("lift", "low_dim", "episode_length", 0, before.files, {}, adaptive.alpha)
    rows = evaluate("episode_length", 0, sets, adaptive, "lift", "low_dim")
    calibration = next(r for r in rows if r["metric"] == "calibration_successes")
    assert calibration["value"] == record.successes and calibration["reason"] == record.describe()


def test_test_cap_below_a_batch_is_refused_in_one_line():
    from fgbench.errors import SpecError
    from fgbench.profile import Profile

    with pytest.raises(SpecError, match="test_cap must be an integer >= test_rollouts"):
        Profile.parse({"name": "x", "low_dim_tasks": ["lift"], "test_rollouts": 30, "test_cap": 20}, "x.toml")
    with pytest.raises(SpecError, match="calib_cap must be an integer >= calib_rollouts"):
        Profile.parse({"name": "x", "low_dim_tasks": ["lift"], "calib_rollouts": 40, "calib_cap": 39}, "x.toml")


def test_the_dev_split_rolls_out_seeds_of_its_own_beside_the_test_results(tmp_path, monkeypatch):
    """`run --split dev` evaluates on test rollouts of seeds no other split uses, with the test
    split's training and calibration rollouts (hence its fits), and writes results/<profile>-dev,
    whose leaderboard says it is no result; an unknown split is a one-line error."""
    from typer.testing import CliRunner

    from fgbench.cli import app
    from fgbench.profile import PROFILES
    from fgbench.protocols import common
    from fgbench.protocols.restart import EPISODE_SEED_BASE

    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path / "results"))
    args = ["run", "--task", "lift", "--profile", "smoke", "--workers", "1", "-d", "episode_length"]
    result = CliRunner().invoke(app, [*args, "--split", "dev"])
    assert result.exit_code == 0, result.output
    assert not (tmp_path / "results" / "smoke").exists()
    dev = pd.read_csv(tmp_path / "results" / "smoke-dev" / "detection.csv")
    assert set(dev.profile) == {"smoke-dev"}
    seeds = dev[dev.metric == "test_rollouts"].reason
    assert seeds.str.startswith(f"seeds {common.SEED_BASE['dev']}-").all() and len(seeds) > 0
    for policy_seed, rows in dev.groupby("policy_seed"):
        test = common.collect_sets("lift", "low_dim", PROFILES.get("smoke"), workers=1, include_test=False,
                                   policy_seed=int(policy_seed)).files
        for files in rows.rollout_files.map(json.loads):
            assert {k: files[k] for k in ("train", "calib", "policy")} == {k: test[k] for k in ("train", "calib", "policy")}
    board = CliRunner().invoke(app, ["leaderboard", "--profile", "smoke", "--split", "dev"])
    assert board.exit_code == 0, board.output
    text = (tmp_path / "results" / "smoke-dev" / "leaderboard.md").read_text()
    assert "profile `smoke`, dev split" in text and "never a result" in text
    # every seeded range is its own
    ends = {name: base + 1_000 for name, base in common.SEED_BASE.items()} | \
        {f"restart {s}": b + 1_000 for s, b in EPISODE_SEED_BASE.items()}
    starts = {**common.SEED_BASE, **{f"restart {s}": b for s, b in EPISODE_SEED_BASE.items()}}
    spans = sorted((starts[k], ends[k]) for k in starts)
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))
    bad = CliRunner().invoke(app, [*args, "--split", "holdout"])
    assert bad.exit_code == 2 and "split 'holdout' unknown" in bad.output
