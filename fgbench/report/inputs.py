"""What the report reads, found by the key its protocol stored it under: the per-step test scores
of a results row by its rollout-file hashes, rollout files by their content hash, a fitted
detector where `calibrated_detector` caches it (fgbench.protocols.common). Nothing is computed."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from fgbench import cache


@dataclass
class ScoreSet:
    """The per-step test scores of one evaluation (one detector, one seed), as evaluate() saved them."""

    detector: str
    seed: int
    scores: list[np.ndarray]
    success: np.ndarray
    condition: np.ndarray
    threshold: float
    path: Path
    sanity: bool = False  # a sanity reference (drawn dashed)

    @property
    def labels(self) -> np.ndarray:  # 1 = failure, the positive class
        return (~self.success.astype(bool)).astype(int)

    @property
    def trajectory(self) -> np.ndarray:
        from fgbench.metrics import trajectory_scores

        return trajectory_scores(self.scores)


def _run_hint(task: str, modality: str, detector: str | None, profile: str, force: bool = False) -> str:
    cmd = f"fgbench run --task {task} --modality {modality}"
    if detector:
        cmd += f" --detector {detector}"
    if profile != "default":
        cmd += f" --profile {profile}"
    return f"`{cmd}{' --force' if force else ''}`"


def load_scores(row: pd.Series) -> tuple[ScoreSet | None, str]:
    """The score file of one detection.csv row (its task, modality, detector, seed, rollout_files),
    or None and why not."""
    from fgbench.protocols.common import scores_path

    files = json.loads(row["rollout_files"])
    path = scores_path(row["task"], row["modality"], row["detector"], int(row["seed"]), files)
    if not path.exists():
        return None, f"no score file {path}"
    with np.load(path) as z:
        n = len(z["success"])
        return ScoreSet(str(row["detector"]), int(row["seed"]), [z[f"scores_{i}"] for i in range(n)],
                        z["success"].astype(bool), z["condition"].astype(str), float(z["threshold"]), path), ""


def find_rollout_file(task: str, modality: str, file_hash: str) -> Path | None:
    """The cached rollout file with this content hash (as recorded in a results row), if any."""
    folder = cache.cache_root() / "rollouts"
    if not folder.is_dir():
        return None
    for path in sorted(folder.glob(f"{task}-{modality}-*.hdf5")):
        if cache.file_hash(path) == file_hash:
            return path
    return None


def detector_pickle(task: str, modality: str, detector: str, seed: int, files: dict, config: dict,
                    alpha: float) -> Path:
    """Where `common.calibrated_detector` caches the fitted detector of these rollouts."""
    from fgbench.protocols.common import detector_path

    return detector_path(task, modality, detector, seed, files, config, alpha)
