"""Offline check: failguard_plus's own score (its BCE head at 54ea036, when this check chose the kNN
score; since then kNN plus the distance term) against a k-nearest-neighbour distance in its own
window embeddings, per detector seed and for the 3-seed average, on one cell's dev-split test rollouts.

    python scripts/embedding_knn_check.py can        # FGBENCH_CACHE holding the dev rollouts and fits

It reads the profile's cached fits (`calibrated_detector`; fits them if absent), embeds every
window of the training successes (every 2nd kept as the bank) and of the test rollouts, and
prints AUROCs over *all* the split's test rollouts (every adaptive batch, so not the protocol's
pooled set: compare the rows with each other, not with detection.csv). Nothing is written.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from fgbench.protocols.common import calibrated_detector
from offline_check import OfflineCheck  # scripts/offline_check.py

K = 5


def main(task: str, split: str = "dev") -> None:
    check = OfflineCheck(task, split)
    profile, sets = check.profile, check.sets

    def report(name: str, per_step: list[np.ndarray]) -> None:
        pooled, within, pools = check.auroc(per_step)
        print(f"{name:24s} all {pooled:.3f}  within {within:.3f} ({pools} pools)", flush=True)

    torch.set_num_threads(1)
    train = [r for r in sets.train if r.success]
    per_seed = {"own": [], "knn": []}
    for seed in range(profile.detector_seeds):
        det = calibrated_detector("failguard_plus", seed, sets, profile, task, "low_dim").detector
        bank = np.concatenate([det.embeddings(r)[0] for r in train])[::2]
        bank /= np.linalg.norm(bank, axis=1, keepdims=True)

        def knn(e: np.ndarray) -> np.ndarray:  # 1 - mean cosine similarity to the K nearest bank windows
            e = e / np.linalg.norm(e, axis=1, keepdims=True)
            return 1 - np.sort(e @ bank.T, axis=1)[:, -K:].mean(1)

        test = [det.embeddings(r) for r in sets.test]
        per_seed["own"].append([s for _, s in test])
        per_seed["knn"].append([knn(e) for e, _ in test])
        for name, scores in per_seed.items():
            report(f"seed {seed} {name}", scores[-1])
    for name, scores in per_seed.items():
        report(f"3-seed mean {name}", [np.mean(steps, axis=0) for steps in zip(*scores)])


if __name__ == "__main__":
    main(*sys.argv[1:])
