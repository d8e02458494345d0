"""Result tables under results/: tidy CSV rows, upserted by key, written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from fgbench.hdf5io import atomic_path


def results_dir() -> Path:
    """FGBENCH_RESULTS, else results/ in the current directory."""
    return Path(os.environ.get("FGBENCH_RESULTS", "results"))


def upsert_rows(path: Path, rows: list[dict], key: list[str]) -> pd.DataFrame:
    """Replace the rows of `path` that share `key` values with `rows`; keep the others."""
    new = pd.DataFrame(rows)
    if path.exists():
        old = pd.read_csv(path)
        if set(key) <= set(old.columns):
            keys_new = set(map(tuple, new[key].astype(str).values))
            old = old[[tuple(r) not in keys_new for r in old[key].astype(str).values]]
        table = pd.concat([old, new], ignore_index=True)
    else:
        table = new
    table = table.sort_values(key, kind="stable").reset_index(drop=True)
    with atomic_path(path) as tmp:
        table.to_csv(tmp, index=False)
    return table
