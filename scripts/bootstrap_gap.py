"""How much of a pooled AUROC gap between two detectors is the test rollouts' sampling: a paired
bootstrap over the pooled test set of one cell, from the cached per-step scores.

    python scripts/bootstrap_gap.py can failguard_plus deep_svdd      # FGBENCH_CACHE with the run's scores

Reads the profile's test rollouts (cached) and each detector's cached scores for every detector
seed (`fgbench run` writes them), takes each rollout's maximum score, and resamples the pooled
set's failures and successes with replacement (each class keeps its count), 2000 times; for each
resample the AUROC of each seed is computed and averaged over seeds, as the leaderboard does.
Prints each detector's mean AUROC with a 95 % percentile interval, and the interval of the
difference. Nothing is written.
"""

from __future__ import annotations

import sys

import numpy as np
from sklearn.metrics import roc_auc_score

from fgbench.profile import PROFILES
from fgbench.protocols.common import collect_sets, scores_path
from fgbench.protocols.detection import _pools

REPS = 2000


def main(task: str, a: str, b: str, modality: str = "low_dim") -> None:
    profile = PROFILES.get("default")
    profile.apply_sim()
    sets = collect_sets(task, modality, profile, workers=1)
    pooled = _pools(sets.test, sets.first_batch or None)["pooled"]
    failed = np.array([not sets.test[i].success for i in pooled])

    def maxima(detector: str) -> np.ndarray:  # (seeds, pooled rollouts)
        out = []
        for seed in range(profile.detector_seeds):
            z = np.load(scores_path(task, modality, detector, seed, sets.files))
            if list(z["success"]) != [r.success for r in sets.test]:
                raise SystemExit(f"the cached scores of {detector} seed {seed} are not of these test rollouts; rerun fgbench run")
            out.append([z[f"scores_{i}"].max() for i in pooled])
        return np.array(out)

    scores = {d: maxima(d) for d in (a, b)}
    auroc = lambda s, idx: np.mean([roc_auc_score(failed[idx], row[idx]) for row in s])  # noqa: E731
    everything = np.arange(len(pooled))
    rng = np.random.default_rng(0)
    fail, succ = np.flatnonzero(failed), np.flatnonzero(~failed)
    draws = {a: [], b: []}
    for _ in range(REPS):
        idx = np.r_[rng.choice(fail, len(fail)), rng.choice(succ, len(succ))]
        for d in draws:
            draws[d].append(auroc(scores[d], idx))
    print(f"{task}/{modality}: pooled set {len(pooled)} rollouts ({len(fail)} failures), {REPS} paired resamples")
    for d in (a, b):
        lo, hi = np.percentile(draws[d], [2.5, 97.5])
        print(f"  {d:16s} {auroc(scores[d], everything):.3f}  [{lo:.3f}, {hi:.3f}]")
    gap = np.array(draws[a]) - np.array(draws[b])
    lo, hi = np.percentile(gap, [2.5, 97.5])
    print(f"  {a} - {b}: {auroc(scores[a], everything) - auroc(scores[b], everything):+.3f}  [{lo:+.3f}, {hi:+.3f}]"
          f"  (share of resamples with {a} ahead: {np.mean(gap > 0):.2f})")


if __name__ == "__main__":
    main(*sys.argv[1:])
