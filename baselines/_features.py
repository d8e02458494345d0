"""Shared input handling of the learned feature-level baselines (deep_svdd, lstm_ed, simplenet).

Each of them reads one vector per control step, either

  input="features"  the policy features f_t = [h_t, a_t] (the same input FailGuard reads), or
  input="low_dim"   the raw low-dimensional observations: every `obs` array of the rollout in sorted
                    key order, each flattened per step and concatenated. Keys ending in "_image"
                    are skipped (camera frames are not low-dim; the image baselines read them).

and standardises it with the mean and standard deviation of the training successes (per dimension,
in float64, std floored at 1e-6 so constant dimensions stay finite). `InputStandardiser` is the one
standardiser of the feature-level detectors: these three, the distance baselines (output in float64)
and FailGuard.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import Sequence

import numpy as np

from fgbench.data import Frame, Rollout
from fgbench.detector import Detector
from fgbench.errors import FgbenchError

INPUTS = ("features", "low_dim")


def check_input(name: str, input: str) -> None:
    if input not in INPUTS:
        raise FgbenchError(f"{name} input {input!r} unknown; choose from {INPUTS}")


def training_successes(name: str, train: Sequence[Rollout], minimum: int = 1) -> list[Rollout]:
    """The successes of `train` (failures are ignored: these detectors learn from successes only)."""
    successes = [r for r in train if r.success]
    if len(successes) < minimum:
        raise FgbenchError(f"{name} needs at least {minimum} training success{'es' if minimum > 1 else ''}, "
                           f"got {len(successes)}; pass rollouts with success=True to fit()")
    return successes


def split_holdout(n: int, fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Indices (train, held_out) of n training trajectories; at least one on each side when n >= 2.
    With a single trajectory both sides are that trajectory (nothing can be held out)."""
    if n < 2:
        return np.arange(n), np.arange(n)
    order = rng.permutation(n)
    k = min(n - 1, max(1, int(round(fraction * n))))
    return np.sort(order[k:]), np.sort(order[:k])


class ChoosesInput:
    """Mixin of the detectors with an `input` option: what they consume is that option."""

    @classmethod
    def traits(cls, **config):
        return replace(super().traits(**config), consumes=config.get("input", "features"))


class InputStandardiser:
    """Picks a detector's per-step input vector from a Rollout or Frame and standardises it: statistics
    in float64, standardised vectors returned as `dtype` (float32 for the networks, float64 for the
    distance baselines)."""

    def __init__(self, name: str, input: str, dtype=np.float32):
        check_input(name, input)
        self.name, self.input = name, input
        self.dtype = np.dtype(dtype).type
        self.keys: list[str] = []
        self.mean: np.ndarray | None = None
        self.std: np.ndarray | None = None

    # -- raw vectors ----------------------------------------------------------------------------
    def _low_dim_keys(self, obs: dict) -> list[str]:
        return sorted(k for k in obs if not k.endswith("_image"))

    def _raw_rollout(self, rollout: Rollout) -> np.ndarray:
        if self.input == "features":
            return np.asarray(rollout.features, dtype=np.float64)
        keys = self.keys or self._low_dim_keys(rollout.obs)
        if not keys:
            raise FgbenchError(f"{self.name} (input='low_dim') got a rollout without low-dim observations "
                               "(its obs dict is empty); load rollouts with their obs, or use input='features'")
        missing = [k for k in keys if k not in rollout.obs]
        if missing:
            raise FgbenchError(f"{self.name} was trained on obs keys {keys}, the rollout lacks {missing}; "
                               "score rollouts recorded with the same observation keys")
        T = len(rollout)
        return np.concatenate([np.asarray(rollout.obs[k], dtype=np.float64).reshape(T, -1) for k in keys], axis=1)

    def _raw_frame(self, frame: Frame) -> np.ndarray:
        if self.input == "features":
            if frame.features is None:
                raise FgbenchError(f"{self.name} reads policy features but frame {frame.t} has none; "
                                   "pass frames with features, or use input='low_dim'")
            return np.asarray(frame.features, dtype=np.float64).reshape(-1)
        missing = [k for k in self.keys if k not in frame.obs]
        if missing:
            raise FgbenchError(f"{self.name} was trained on obs keys {self.keys}, frame {frame.t} lacks {missing}; "
                               "pass frames with the same low-dim observations, or use input='features'")
        return np.concatenate([np.asarray(frame.obs[k], dtype=np.float64).reshape(-1) for k in self.keys])

    # -- fitting and standardising --------------------------------------------------------------
    def fit(self, successes: Sequence[Rollout]) -> list[np.ndarray]:
        """Learn mean/std from the successes; returns their standardised (T, D) arrays."""
        if self.input == "low_dim":
            self.keys = self._low_dim_keys(successes[0].obs)
            if not self.keys:
                raise FgbenchError(f"{self.name} (input='low_dim') got training rollouts without low-dim "
                                   "observations (obs is empty); load rollouts with their obs, or use input='features'")
        raw = [self._raw_rollout(r) for r in successes]
        dims = sorted({x.shape[1] for x in raw})
        if len(dims) > 1:
            raise FgbenchError(f"{self.name} got training successes of different {self.input} dimensions {dims}; "
                               "train on rollouts of one policy and task")
        stacked = np.concatenate(raw)
        self.mean, self.std = stacked.mean(0), np.maximum(stacked.std(0), 1e-6)
        return [self._apply(x) for x in raw]

    @property
    def dim(self) -> int:
        return len(self.mean)

    def _apply(self, x: np.ndarray) -> np.ndarray:
        if x.shape[-1] != len(self.mean):
            what = "features" if self.input == "features" else f"low-dim obs (keys {self.keys})"
            raise FgbenchError(f"{self.name} was trained on {len(self.mean)}-d {what}, got {x.shape[-1]}-d; "
                               "score rollouts of the policy and task it was trained for")
        return ((x - self.mean) / self.std).astype(self.dtype)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Raw input vectors (..., D), already picked, standardised."""
        self._require_fitted()
        return self._apply(np.asarray(x, dtype=np.float64))

    def rollout(self, rollout: Rollout) -> np.ndarray:
        """(T, D) standardised."""
        self._require_fitted()
        return self._apply(self._raw_rollout(rollout))

    def frame(self, frame: Frame) -> np.ndarray:
        """(D,) standardised."""
        self._require_fitted()
        return self._apply(self._raw_frame(frame))

    def _require_fitted(self) -> None:
        if self.mean is None:
            raise FgbenchError(f"{self.name} is not fitted: call fit() before scoring")


class SingleFrameDetector(ChoosesInput, Detector):
    """A detector that scores every step on its own (Deep SVDD, SimpleNet): subclasses set
    `self.inputs` (an InputStandardiser) and `self.cfg` in `fit`, and define `_fitted()` and
    `_score(x)` for a batch of standardised inputs; streaming and batch scoring then agree."""

    def _fitted(self) -> bool:
        raise NotImplementedError

    def _score(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _require_fitted(self) -> None:
        if not self._fitted():
            raise FgbenchError(f"{self.name} is not fitted: call fit() before scoring")

    def reset(self) -> None:
        self._require_fitted()

    def step(self, frame: Frame) -> float:
        self._require_fitted()
        return float(self._score(self.inputs.frame(frame)[None])[0])

    def score(self, rollout: Rollout) -> np.ndarray:
        self._require_fitted()
        return self._score(self.inputs.rollout(rollout))

    def describe(self) -> dict:
        return asdict(self.cfg)
