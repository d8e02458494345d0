"""Result tables: a new evaluation replaces every row of the old one, and nothing else."""

import pandas as pd

from fgbench.results import upsert_rows

KEY = ["task", "detector", "seed", "pool", "metric"]  # an evaluation = (task, detector, seed)


def _row(seed, pool, value, detector="failguard"):
    return {"task": "lift", "detector": detector, "seed": seed, "pool": pool, "metric": "auroc", "value": value}


def test_a_rerun_replaces_its_whole_evaluation_and_keeps_the_others(tmp_path):
    path = tmp_path / "detection.csv"
    upsert_rows(path, [_row(0, "pooled", 0.5), _row(0, "ood_texture_within", 0.6), _row(1, "pooled", 0.7),
                       _row(0, "pooled", 0.4, detector="knn")], key=KEY)
    # seed 0 is re-evaluated on a test set without ood_texture: its old pool must not linger
    table = upsert_rows(path, [_row(0, "pooled", 0.55)], key=KEY)
    assert len(table) == 3
    fg0 = table[(table.detector == "failguard") & (table.seed == 0)]
    assert list(fg0.pool) == ["pooled"] and fg0.value.item() == 0.55
    assert pd.read_csv(path).equals(table)
    # a table not keyed by pool and metric supersedes by its full key
    policies = tmp_path / "policies.csv"
    upsert_rows(policies, [{"task": "lift", "variant": "a", "rate": 1}, {"task": "lift", "variant": "b", "rate": 2}],
                key=["task", "variant"])
    table = upsert_rows(policies, [{"task": "lift", "variant": "a", "rate": 3}], key=["task", "variant"])
    assert sorted(table.rate) == [2, 3]


def test_every_table_is_also_written_as_parquet(tmp_path):
    path = tmp_path / "detection.csv"
    rows = [{**_row(0, "pooled", 0.5), "reason": "", "n_fail": 3}, {**_row(1, "pooled", float("nan")),
                                                                   "reason": "no failures in this set"}]
    table = upsert_rows(path, rows, key=KEY)
    parquet = pd.read_parquet(path.with_suffix(".parquet"))
    assert list(parquet.columns) == list(table.columns) and len(parquet) == 2
    assert parquet.value.iloc[0] == 0.5 and pd.isna(parquet.value.iloc[1])
    assert list(parquet.reason.fillna("")) == ["", "no failures in this set"]



def test_an_integer_column_that_some_rows_leave_blank_stays_integer(tmp_path):
    path = tmp_path / "policies.csv"
    upsert_rows(path, [{"task": "lift", "step": 6000, "rate": 0.5}], key=["task"])
    upsert_rows(path, [{"task": "can", "step": None, "rate": 1.0}], key=["task"])
    upsert_rows(path, [{"task": "square", "step": None, "rate": 0.25}], key=["task"])  # 6000 read back as a float
    assert path.read_text().splitlines() == ["task,step,rate", "can,,1.0", "lift,6000,0.5", "square,,0.25"]
    assert pd.read_parquet(path.with_suffix(".parquet")).step.tolist()[1] == 6000
