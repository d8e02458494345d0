"""Example detector for fgbench: how a method author plugs a detector into the benchmark.

The score of a step is the largest absolute z-score over the dimensions of its features [h, a],
with mean and standard deviation from the training successes. fgbench finds the class through the
`fgbench.detectors` entry point in pyproject.toml; no change to fgbench itself is needed.
"""

from __future__ import annotations

import numpy as np

from fgbench.data import Frame, Rollout
from fgbench.detector import Detector
from fgbench.errors import FgbenchError


class ZScore(Detector):
    consumes = "features"  # reads Frame.features = [h, a]; "low_dim" and "images" are the others

    def fit(self, train: list[Rollout]) -> None:
        # the protocol passes training successes only (this detector does not declare needs_failures)
        x = np.concatenate([r.features for r in train])
        self.mean, self.std = x.mean(0), x.std(0) + 1e-6

    def reset(self) -> None:
        pass  # single-frame: nothing to forget between episodes

    def step(self, frame: Frame) -> float:
        return float(self._z(frame.features[None])[0])

    def score(self, rollout: Rollout) -> np.ndarray:  # optional: a vectorised equal of streaming
        return self._z(rollout.features)

    def _z(self, f: np.ndarray) -> np.ndarray:
        if not hasattr(self, "mean"):
            raise FgbenchError("zscore is not fitted: call fit() before scoring")
        if f.shape[-1] != len(self.mean):
            raise FgbenchError(f"zscore was fitted on {len(self.mean)}-d features, got {f.shape[-1]}-d")
        return np.abs((f - self.mean) / self.std).max(-1)
