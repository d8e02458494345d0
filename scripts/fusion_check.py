"""Offline check: failguard_plus's embedding-kNN score fused with a distance in its raw inputs, per
detector seed, on one cell's dev-split test rollouts.

    python scripts/fusion_check.py can        # FGBENCH_CACHE holding the dev rollouts and fits

For each of the profile's cached fits it computes, per step of every test rollout, the fitted
detector's own score (1 - mean cosine similarity to the 5 nearest training-success windows in its
embeddings) and two distances in its standardised inputs ([h, a] and the phase): the Mahalanobis
distance (Ledoit-Wolf) and the Euclidean distance to the 5th nearest training step. Each is put in
units of its own null: the median, over the training successes, of a success's maximum score
when it is scored against the other successes only (5 folds by trajectory). The fused score is
emb / null_emb + w x raw / null_raw. AUROCs are over *all* the split's test rollouts (every
adaptive batch, so not the protocol's pooled set: compare rows with each other, not with
detection.csv). Nothing is written.
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from sklearn.covariance import LedoitWolf
from sklearn.neighbors import NearestNeighbors

from fgbench.protocols.common import calibrated_detector
from offline_check import OfflineCheck  # scripts/offline_check.py

K, FOLDS = 5, 5
WEIGHTS = (0.25, 0.5, 1.0, 2.0, 1e6)  # 1e6: the raw distance alone


def cosine_knn(e: np.ndarray, bank: np.ndarray) -> np.ndarray:
    e = e / np.linalg.norm(e, axis=1, keepdims=True)
    return 1 - np.sort(e @ bank.T, axis=1)[:, -K:].mean(1)


def raw_distances(train_x: list[np.ndarray]):
    """Fitted on the steps of `train_x`: a function of (T, D) steps -> {name: (T,) distance}."""
    x = np.concatenate(train_x)
    maha = LedoitWolf().fit(x)
    nn = NearestNeighbors(n_neighbors=K).fit(x)
    return lambda f: {"maha": np.sqrt(maha.mahalanobis(f)), "knn": nn.kneighbors(f)[0][:, -1]}


def main(task: str, split: str = "dev") -> None:
    check = OfflineCheck(task, split)
    profile, sets = check.profile, check.sets
    auroc = lambda per_step: check.auroc(per_step)[:2]  # noqa: E731

    torch.set_num_threads(1)
    train = [r for r in sets.train if r.success]
    fold = np.arange(len(train)) % FOLDS
    table: dict[str, list] = {}
    for seed in range(profile.detector_seeds):
        det = calibrated_detector("failguard_plus", seed, sets, profile, task, "low_dim").detector
        stride = det.cfg.knn_stride
        train_e = [det.embeddings(r)[0] for r in train]
        train_x = [det.inputs.rollout(r).astype(np.float64) for r in train]
        null = {"emb": [], "maha": [], "knn": []}
        for f in range(FOLDS):
            rest = [j for j in range(len(train)) if fold[j] != f]
            bank = np.concatenate([train_e[j][::stride] for j in rest])
            bank /= np.linalg.norm(bank, axis=1, keepdims=True)
            raw = raw_distances([train_x[j] for j in rest])
            for j in np.flatnonzero(fold == f):
                null["emb"].append(cosine_knn(train_e[j], bank).max())
                for name, d in raw(train_x[j]).items():
                    null[name].append(d.max())
        scale = {name: float(np.median(v)) for name, v in null.items()}
        bank = np.concatenate([e[::stride] for e in train_e])
        bank /= np.linalg.norm(bank, axis=1, keepdims=True)
        raw = raw_distances(train_x)
        emb, dist = [], {"maha": [], "knn": []}
        for r in sets.test:
            emb.append(cosine_knn(det.embeddings(r)[0], bank) / scale["emb"])
            for name, d in raw(det.inputs.rollout(r).astype(np.float64)).items():
                dist[name].append(d / scale[name])
        print(f"seed {seed}: nulls {', '.join(f'{k} {v:.3g}' for k, v in scale.items())}", flush=True)
        table.setdefault("emb alone", []).append(auroc(emb))
        for name in dist:
            for w in WEIGHTS:
                label = f"emb + {w:g} x {name}" if w < 1e6 else f"{name} alone"
                table.setdefault(label, []).append(auroc([e + w * d for e, d in zip(emb, dist[name])]))
    for label, rows in table.items():
        pooled, within = np.array(rows).T
        print(f"{label:22s} all {' / '.join(f'{p:.3f}' for p in pooled)} (mean {pooled.mean():.3f}, "
              f"std {pooled.std(ddof=1):.3f})  within {within.mean():.3f}")


if __name__ == "__main__":
    main(*sys.argv[1:])
