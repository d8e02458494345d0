"""Distance baselines on the same [h, a] features FailGuard reads: cheap, and the bar it must clear.

Both standardise features with the training successes' statistics (the shared InputStandardiser,
here in float64) and score every step on its own (no temporal context).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from sklearn.covariance import LedoitWolf
from sklearn.neighbors import NearestNeighbors

from fgbench.baselines._features import InputStandardiser, training_successes
from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector


class _FeatureDetector(Detector):
    """Per-step detector over standardised features; subclasses define `_fit` and `_distance`."""

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed=seed, **config)
        self.inputs = InputStandardiser(self.name, "features", dtype=np.float64)

    def fit(self, train: Sequence[Rollout]) -> None:
        self._fit(np.concatenate(self.inputs.fit(training_successes(self.name, train))))

    def reset(self) -> None:
        pass

    def step(self, frame: Frame) -> float:
        return float(self._distance(self.inputs.frame(frame)[None])[0])

    def score(self, rollout: Rollout) -> np.ndarray:
        return self._distance(self.inputs.rollout(rollout))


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
