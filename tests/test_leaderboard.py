"""leaderboard.md from results tables alone: aggregation, ranking rules, not-run reasons, errors."""

import json

import numpy as np
import pytest

from fgbench import leaderboard as lb
from fgbench.errors import FgbenchError
from fgbench.results import upsert_rows

PROV = {"git_commit": "abc123", "command": "fgbench run --task lift", "created": "2026-12-14T00:00:00+00:00",
        "torch": "2.14.1", "robosuite": "1.5.2", "mujoco": "3.9.0", "python": "3.11.7"}


def _rows(detector, seed, auroc, n_fail=30, n_success=40, task="lift"):
    base = {"task": task, "modality": "low_dim", "profile": "t", "detector": detector, "seed": seed,
            "detector_config": json.dumps({}), **PROV}
    counts = {"n_fail": n_fail, "n_success": n_success, "insufficient": min(n_fail, n_success) < 20}
    return [
        {**base, "pool": "pooled", "metric": "auroc", "value": auroc, "reason": "", **counts},
        {**base, "pool": "pooled", "metric": "auprc", "value": auroc / 2, "reason": "", **counts},
        {**base, "pool": "all", "metric": "step_latency_ms", "value": 0.5, "reason": ""},
        {**base, "pool": "ood_x_vs_in_domain", "metric": "auroc", "value": auroc, "reason": "",
         "n_fail": 5, "n_success": 40, "insufficient": True},
    ]


def _write(tmp_path, rows, name="detection"):
    upsert_rows(tmp_path / "t" / f"{name}.csv", rows, key=["task", "modality", "detector", "seed", "pool", "metric"])


def test_means_over_seeds_best_method_in_bold_and_sanity_never_ranked(tmp_path):
    rows = _rows("failguard", 0, 0.70) + _rows("failguard", 1, 0.80) + _rows("knn", 0, 0.60)
    rows += _rows("episode_length", 0, 0.95)  # a sanity detector beating everyone is shown, not ranked
    _write(tmp_path, rows)
    text = lb.build(tmp_path, "t")
    assert "**0.750 ± 0.071**" in text  # failguard: mean ± sample std of 0.70 and 0.80
    assert "**0.950" not in text and "0.950" in text
    assert "paper 1.000" in text  # the paper's lift low-dim FailGuard AUROC beside ours
    assert "30 failures, 40 successes" in text
    assert "fgbench run --task lift" in text and "abc123" in text


def test_insufficient_pools_are_shown_but_not_ranked(tmp_path):
    _write(tmp_path, _rows("failguard", 0, 0.9, n_fail=5) + _rows("knn", 0, 0.6, n_fail=5))
    text = lb.build(tmp_path, "t")
    assert "insufficient: not ranked" in text
    table_rows = [line for line in text.splitlines() if line.startswith(("| failguard", "| knn"))]
    assert table_rows and not any("**" in line for line in table_rows)
    assert "| ood_x_vs_in_domain | 5 / 40 | insufficient | insufficient |" in text


def test_not_run_detectors_get_their_reason_not_a_score(tmp_path):
    rows = _rows("failguard", 0, 0.8)
    rows.append({"task": "lift", "modality": "low_dim", "detector": "anomalyclip", "seed": 0, "pool": "all",
                 "metric": "not_run", "value": np.nan, "reason": "weights missing: put ViT-L-14-336 in ~/w", **PROV})
    _write(tmp_path, rows)
    text = lb.build(tmp_path, "t")
    assert "- `anomalyclip`: weights missing: put ViT-L-14-336 in ~/w" in text
    assert "| anomalyclip |" not in text


def test_output_is_deterministic_and_written_atomically(tmp_path):
    _write(tmp_path, _rows("failguard", 0, 0.8))
    out = tmp_path / "board.md"
    lb.write(tmp_path, "t", out)
    first = out.read_text()
    lb.write(tmp_path, "t", out)
    assert out.read_text() == first
    assert not list(tmp_path.glob(".board.md.*"))


def test_missing_or_corrupt_results_say_what_to_run(tmp_path):
    with pytest.raises(FgbenchError, match="fgbench run --all --profile t"):
        lb.build(tmp_path, "t")
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "detection.csv").write_bytes(b"\xff\xfe\x00garbage\x00\n\"unclosed")
    with pytest.raises(FgbenchError, match="not a readable results table"):
        lb.build(tmp_path, "t")


def test_ablation_table_sits_beside_the_paper_table_4(tmp_path):
    _write(tmp_path, _rows("failguard", 0, 0.8))
    rows = []
    for name, v in (("full", 0.8), ("no_bce", 0.6)):
        for r in _rows("failguard", 0, v, task="square"):
            rows.append({**r, "modality": "image", "ablation": name})
    upsert_rows(tmp_path / "t" / "ablation.csv", rows, key=["task", "modality", "ablation", "seed", "pool", "metric"])
    text = lb.build(tmp_path, "t")
    section = text.split("## FailGuard ablations")[1]
    assert "| no_bce | 0.600 | 0.300 | 0.803 / 0.890 |" in section
    assert "| full | 0.800 | 0.400 | 0.996 / 0.999 |" in section


def test_paper_reference_covers_every_task_and_modality():
    ref = lb.paper_reference()
    for modality in ("low_dim", "image"):
        assert set(ref["detection"][modality]) == {"lift", "can", "square", "tool_hang", "transport"}
        for values in ref["detection"][modality].values():
            assert set(values) == {"failguard", "deep_svdd", "lstm_ed", "simplenet", "anomalyclip", "saa_plus"}


def test_tables_of_one_cell_from_different_policies_are_flagged(tmp_path):
    files = lambda policy: json.dumps({"train": "t1", "policy": policy})  # noqa: E731
    _write(tmp_path, [{**r, "rollout_files": files("aaaa")} for r in _rows("failguard", 0, 0.8)])
    text = lb.build(tmp_path, "t")
    assert "different policy checkpoints" not in text and "lift/low_dim `aaaa`" in text
    timing = [{**r, "rollout_files": files("bbbb"), "case": "shift"} for r in _rows("failguard", 0, 0.7)]
    upsert_rows(tmp_path / "t" / "timing.csv", timing, key=["task", "modality", "detector", "seed", "pool", "metric"])
    text = lb.build(tmp_path, "t")
    assert "the lift/low_dim tables come from different policy checkpoints" in text
    assert "`detection` aaaa" in text and "`timing` bbbb" in text


def test_tables_of_one_cell_from_different_fits_are_flagged(tmp_path):
    # the calibrated threshold identifies a fit: can's timing table once kept thresholds of fits the
    # detection table had since replaced (fit code changed), and nothing said so
    def with_tau(rows, tau, **extra):
        tau_row = {**rows[0], "pool": "all", "metric": "threshold", "value": tau, "reason": ""}
        return [{**r, **extra} for r in [*rows, tau_row]]

    _write(tmp_path, with_tau(_rows("failguard", 0, 0.8), 0.4123) + with_tau(_rows("knn", 0, 0.6), float("inf")))
    ablation = with_tau(_rows("failguard", 0, 0.8), 0.4123, ablation="full") \
        + with_tau(_rows("failguard", 0, 0.7), 0.9, ablation="no_bce")  # another config: another fit, not compared
    upsert_rows(tmp_path / "t" / "ablation.csv", ablation,
                key=["task", "modality", "detector", "seed", "pool", "metric", "ablation"])
    timing = with_tau(_rows("knn", 0, 0.6), float("inf"), case="shift")
    upsert_rows(tmp_path / "t" / "timing.csv", timing, key=["task", "modality", "detector", "seed", "pool", "metric"])
    assert "different fits" not in lb.build(tmp_path, "t")

    timing = with_tau(_rows("failguard", 0, 0.7), 0.3977, case="shift")
    upsert_rows(tmp_path / "t" / "timing.csv", timing, key=["task", "modality", "detector", "seed", "pool", "metric"])
    text = lb.build(tmp_path, "t")
    assert "the lift/low_dim tables used different fits of the same detector" in text
    assert "failguard seed 0: `detection` τ=0.4123, `ablation` τ=0.4123, `timing` τ=0.3977" in text
    assert "knn" not in text.split("different fits")[1].split("\n")[0]


def test_redirected_results_never_overwrite_the_committed_leaderboard(monkeypatch, tmp_path):
    """`FGBENCH_RESULTS=/scratch fgbench run --all` once rewrote the checkout's leaderboard.md from
    the scratch results; a redirected run's leaderboard goes beside its results."""
    from pathlib import Path

    from fgbench.leaderboard import default_output

    monkeypatch.delenv("FGBENCH_RESULTS")
    assert default_output("default") == Path("leaderboard.md")
    assert default_output("smoke") == Path("results") / "smoke" / "leaderboard.md"
    monkeypatch.setenv("FGBENCH_RESULTS", str(tmp_path))
    assert default_output("default") == tmp_path / "default" / "leaderboard.md"


def test_several_policies_report_the_spread_over_policies_and_seeds_within(tmp_path):
    """Policy 0's seeds score 0.70 and 0.74, policy 1's 0.80 and 0.84: the score is the mean of the
    policies' means (0.77) ± their std (0.0707), the seeds' spread within a policy (0.028) in
    brackets, and the pools' counts add both policies' rollouts."""
    rows = []
    for policy_seed, (a, b) in enumerate([(0.70, 0.74), (0.80, 0.84)]):
        rows += [{**r, "policy_seed": policy_seed} for r in _rows("knn", 0, a) + _rows("knn", 1, b)]
    upsert_rows(tmp_path / "t" / "detection.csv", rows,
                key=["task", "modality", "policy_seed", "detector", "seed", "pool", "metric"])
    text = lb.build(tmp_path, "t")
    assert "0.770 ± 0.071 (seeds ± 0.028)" in text
    assert "Each cell has up to 2 policies" in text and "mean ± std over policies" in text
    assert "Pooled test sets of 2 policies (each its own rollouts): 60 failures, 80 successes" in text


def test_tables_written_before_policy_seeds_read_as_policy_zero(tmp_path):
    """A table without the policy_seed column (every table before it existed) is one policy's; the
    next upsert with the new key supersedes its rows instead of keeping both."""
    from fgbench.results import read_table

    _write(tmp_path, _rows("knn", 0, 0.6))
    path = tmp_path / "t" / "detection.csv"
    assert "policy_seed" not in path.read_text().splitlines()[0]
    assert set(read_table(path).policy_seed) == {0}
    upsert_rows(path, [{**r, "policy_seed": 0} for r in _rows("knn", 0, 0.9)],
                key=["task", "modality", "policy_seed", "detector", "seed", "pool", "metric"])
    table = read_table(path)
    assert list(table[(table.pool == "pooled") & (table.metric == "auroc")].value) == [0.9]
    assert "0.900" in lb.build(tmp_path, "t") and "policies" not in lb.build(tmp_path, "t").split("## Detection")[1][:300]


def test_the_demos_each_cell_learnt_from_are_named(tmp_path):
    _write(tmp_path, _rows("failguard", 0, 0.8))  # rows from before demos_source existed: scripted
    assert "Every policy in these tables learnt from fgbench's scripted-expert demos" in lb.build(tmp_path, "t")
    _write(tmp_path, [{**r, "demos_source": "low_dim_v15.hdf5@0123456789abcdef"}
                      for r in _rows("failguard", 0, 0.8, task="can")])
    text = lb.build(tmp_path, "t")
    assert "- can/low_dim: low_dim_v15.hdf5@0123456789abcdef" in text and "- lift/low_dim: scripted expert" in text


def test_oracles_get_their_own_table_and_are_never_bold(tmp_path):
    rows = _rows("failguard", 0, 0.70) + [{**r, "detector_kind": "oracle"} for r in _rows("safe_mlp", 0, 0.99)]
    _write(tmp_path, rows)
    text = lb.build(tmp_path, "t")
    overview, oracles = text.split("### Oracles")[0], text.split("### Oracles")[1].split("###")[0]
    assert "safe_mlp" not in overview and "| safe_mlp *(oracle)* | 0.990" in oracles
    assert "**0.700**" in text and "**0.990" not in text  # the success-only method keeps the bold
    assert "| safe_mlp *(oracle)* | 0.990" in text.split("### lift / low_dim")[1]


def test_overview_sets_within_condition_auroc_beside_pooled_with_what_is_behind_it(tmp_path):
    """Within = the mean over the cell's scored within pools only (20 of each class); the line under
    the table names those pools and their counts, and the test sets' seeds and stop reasons follow
    the cell's per-source table."""
    def within(detector, auroc, pool, n_fail, n_success):
        return {"task": "lift", "modality": "low_dim", "profile": "t", "detector": detector, "seed": 0,
                "detector_config": "{}", "pool": pool, "metric": "auroc", "value": auroc, "reason": "",
                "n_fail": n_fail, "n_success": n_success, "insufficient": min(n_fail, n_success) < 20, **PROV}

    rows = _rows("failguard", 0, 0.70) + _rows("knn", 0, 0.60)
    rows += [within("failguard", 0.80, "a_within", 20, 25), within("knn", 0.90, "a_within", 20, 25),
             within("failguard", 0.60, "b_within", 22, 30), within("knn", 0.60, "b_within", 22, 30),
             within("failguard", 0.99, "c_within", 3, 40), within("knn", 0.10, "c_within", 3, 40)]  # insufficient
    rows.append({**rows[-1], "metric": "test_rollouts", "value": 43.0, "n_fail": np.nan, "n_success": np.nan,
                 "insufficient": np.nan, "reason": "seeds 30000-30042 (2 batches): 3 failures, 40 successes; why"})
    rows.append({**rows[-1], "pool": "all", "metric": "calibration_successes", "value": 19.0,
                 "reason": "seeds 20000-20079 (2 batches): 61 failures, 19 successes; enough"})
    _write(tmp_path, rows)
    text = lb.build(tmp_path, "t")
    assert "| failguard | **0.700** (paper 1.000) | 0.700 |" in text  # within (0.80 + 0.60) / 2, not c's 0.99
    assert "| knn | 0.600 | **0.750** |" in text
    assert "- lift / low_dim: 1 policy; pooled 70 test rollouts (30 failures); within: a (20 / 25), b (22 / 30)" in text
    assert "- c: seeds 30000-30042 (2 batches): 3 failures, 40 successes; why" in text
    assert "- calib: seeds 20000-20079 (2 batches): 61 failures, 19 successes; enough" in text


def test_cells_name_the_policy_behind_the_rows_and_why_a_cell_has_none(tmp_path):
    from fgbench.pipeline import POLICIES_KEY

    files = json.dumps({"train": "t1", "policy": "aaaa"})
    _write(tmp_path, [{**r, "rollout_files": files} for r in _rows("failguard", 0, 0.8)])

    def policy(task, successes, policy_hash, policy_class="bc", modality="low_dim"):
        return {"task": task, "modality": modality, "variant": "in_domain", "rollouts": 50, "successes": successes,
                "success_rate": successes / 50, "policy_hash": policy_hash, "policy_class": policy_class,
                "policy_seed": 0, "demos_source": "scripted expert", "n_demos": 50, "train_steps": 5000,
                "train_seconds": 60.0, "rollout_steps_per_s_per_worker": 40.0}

    rows = [policy("lift", 45, "aaaa"), policy("transport", 22, "tttt", "bc_rnn"),
            policy("tool_hang", 18, "hhhh", "bc_rnn")]  # 0.36: above tool_hang's target of 0.3
    upsert_rows(tmp_path / "policies.csv", rows, key=POLICIES_KEY)
    section = lb.build(tmp_path, "t").split("## Cells")[1].split("\n## ")[0]
    cells = {tuple(line.split(" | ")[:2]): line for line in section.splitlines() if line.startswith("| ")}
    assert len(cells) == 1 + 10  # the header and every task file's two modalities
    assert "`success_target` (can, lift, square, transport 0.5; tool_hang 0.3)" in section
    assert cells[("| lift", "low_dim")].startswith("| lift | low_dim | 45/50 | ✓ |")
    assert "no policy reaches the in-domain success target 0.5" in cells[("| transport", "low_dim")]
    assert "best 22/50 (bc_rnn)" in cells[("| transport", "low_dim")]
    assert "not run yet (`fgbench run --task tool_hang --modality low_dim --profile t`)" in cells[("| tool_hang", "low_dim")]
    assert "no policy trained yet (`fgbench train-policy --task square --modality image`)" in cells[("| square", "image")]

    # the rows' policy has no evaluation of its own: the cell says so instead of another checkpoint's rate
    upsert_rows(tmp_path / "policies.csv", [{**policy("lift", 48, "bbbb"), "train_seconds": float("nan")}],
                key=POLICIES_KEY)
    text = lb.build(tmp_path, "t")
    assert "| lift | low_dim | bc | 0 | in_domain | 48/50 | 0.96 | 50 | scripted expert | 5000 | last | – | 40 |" in text
    assert "| lift | low_dim | `aaaa` not evaluated (`fgbench train-policy --task lift --modality low_dim` evaluates it)" in text
