"""Distance baselines on the same [h, a] features FailGuard reads: cheap, and the bar it must clear.

Both standardise features with the training successes' statistics and score every step on its
own (no temporal context).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from sklearn.covariance import LedoitWolf
from sklearn.neighbors import NearestNeighbors

from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector
from fgbench.errors import FgbenchError


class _FeatureDetector(Detector):
    """Per-step detector over standardised features; subclasses define `_fit` and `_distance`."""

    def fit(self, train: Sequence[Rollout]) -> None:
        successes = [r for r in train if r.success]
        if not successes:
            raise FgbenchError(f"{self.name} needs at least one training success")
        x = np.concatenate([r.features for r in successes]).astype(np.float64)
        self.mean, self.std = x.mean(0), np.maximum(x.std(0), 1e-6)
        self._fit((x - self.mean) / self.std)

    def _standardise(self, f: np.ndarray) -> np.ndarray:
        if not hasattr(self, "mean"):
            raise FgbenchError(f"{self.name} is not fitted: call fit() before scoring")
        if f.shape[-1] != len(self.mean):
            raise FgbenchError(f"{self.name} was trained on {len(self.mean)}-d features, got {f.shape[-1]}-d")
        return (np.asarray(f, dtype=np.float64) - self.mean) / self.std

    def reset(self) -> None:
        pass

    def step(self, frame: Frame) -> float:
        return float(self._distance(self._standardise(frame.features)[None])[0])

    def score(self, rollout: Rollout) -> np.ndarray:
        return self._distance(self._standardise(rollout.features))


@register_detector("mahalanobis")
class Mahalanobis(_FeatureDetector):
    """Squared Mahalanobis distance to the training steps, Ledoit-Wolf shrunk covariance."""

    def _fit(self, x: np.ndarray) -> None:
        self.model = LedoitWolf().fit(x)

    def _distance(self, x: np.ndarray) -> np.ndarray:
        return self.model.mahalanobis(x)


@register_detector("knn")
class KNearest(_FeatureDetector):
    """Euclidean distance to the k-th nearest training step (k = 5 by default)."""

    MAX_REFERENCE = 20000  # training steps kept as references (a seeded subsample beyond that)

    def __init__(self, seed: int = 0, k: int = 5, **config):
        super().__init__(seed=seed, **config)
        self.k = int(k)

    def _fit(self, x: np.ndarray) -> None:
        if len(x) > self.MAX_REFERENCE:
            x = x[np.random.default_rng(self.seed).choice(len(x), self.MAX_REFERENCE, replace=False)]
        self.model = NearestNeighbors(n_neighbors=min(self.k, len(x))).fit(x)

    def _distance(self, x: np.ndarray) -> np.ndarray:
        dist, _ = self.model.kneighbors(x)
        return dist[:, -1]
