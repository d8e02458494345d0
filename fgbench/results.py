"""Result tables under results/: tidy CSV rows (and the same table as Parquet beside it), upserted by
key, written atomically, one writer at a time (runs that share a results folder lose no rows)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from fgbench.cache import atomic_path, lock


def results_dir() -> Path:
    """FGBENCH_RESULTS, else results/ in the current directory."""
    return Path(os.environ.get("FGBENCH_RESULTS", "results"))


# Columns added after tables were first written, and what their rows meant: every row before them
# came from the one policy each cell had, an MLP trained with seed 0 on fgbench's own demos, rolled
# out on the machine that wrote the table (no bundle).
COLUMN_DEFAULTS = {"policy_seed": 0, "policy_class": "bc", "demos_source": "scripted expert", "bundle": ""}


def with_defaults(table: pd.DataFrame, columns=COLUMN_DEFAULTS) -> pd.DataFrame:
    """`table` with the COLUMN_DEFAULTS columns among `columns` it lacks (or leaves blank) filled in."""
    table = table.copy()
    for column, value in COLUMN_DEFAULTS.items():
        if column in columns:
            table[column] = table[column].fillna(value) if column in table else value
    if "policy_seed" in table:
        table["policy_seed"] = table["policy_seed"].astype(int)
    return table


def read_table(path: Path) -> pd.DataFrame:
    """A results table as pandas reads it, with COLUMN_DEFAULTS filled in."""
    return with_defaults(pd.read_csv(path))


def upsert_rows(path: Path, rows: list[dict], key: list[str]) -> pd.DataFrame:
    """Write `rows` into the table at `path`, replacing the rows they supersede, and sort by `key`.

    A protocol writes all pools and metrics of one evaluation at once, so when `key` ends with
    ("pool", "metric") a new row supersedes every old row of its evaluation (same values in the key
    columns before those two): pools or metrics an earlier run wrote do not linger beside the new
    ones. Other tables (keyed by e.g. task) supersede rows with the same full key."""
    with lock(path):  # read, merge and write as one step, or a concurrent run's rows are lost
        return _upsert(path, pd.DataFrame(rows), key)


def _upsert(path: Path, new: pd.DataFrame, key: list[str]) -> pd.DataFrame:
    match = key[:-2] if key[-2:] == ["pool", "metric"] else key
    if path.exists():
        # rows written before a column existed get its default, but only in tables whose rows have it
        old = with_defaults(pd.read_csv(path), columns=set(new.columns))
        if set(match) <= set(old.columns):
            superseded = set(map(tuple, new[match].astype(str).values))
            old = old[[tuple(r) not in superseded for r in old[match].astype(str).values]]
        table = pd.concat([old, new], ignore_index=True)
    else:
        table = new
    table = _blank_int_columns_as_int(table.sort_values(key, kind="stable").reset_index(drop=True))
    with atomic_path(path) as tmp:
        table.to_csv(tmp, index=False)
    write_parquet(table, path.with_suffix(".parquet"))
    return table


def _blank_int_columns_as_int(table: pd.DataFrame) -> pd.DataFrame:
    """Integer columns that some rows leave blank (a policy's selected step): pandas holds them as
    floats or objects, which the CSV would print as "6000.0"; keep them nullable integers instead."""
    for col in table.columns:
        values = table[col]
        if values.dtype != float and not (values.dtype == object and values.map(_number_or_blank).all()):
            continue
        given = pd.to_numeric(values.dropna())
        if len(given) < len(values) and len(given) and bool(((given % 1) == 0).all()):
            table[col] = pd.to_numeric(values).astype("Int64")
    return table


def _number_or_blank(v) -> bool:
    return v is None or (isinstance(v, (int, float, np.number)) and not isinstance(v, bool))


def write_parquet(table: pd.DataFrame, path: Path) -> None:
    """The CSV's table as Parquet (typed columns; mixed-type object columns stored as text)."""
    table = table.copy()
    for col in table.columns[table.dtypes == object]:
        table[col] = table[col].map(lambda v: None if v is None or (isinstance(v, float) and pd.isna(v)) else str(v))
    with atomic_path(path) as tmp:
        table.to_parquet(tmp, index=False)
