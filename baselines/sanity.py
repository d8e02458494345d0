"""Sanity detectors that every table shows beside the methods.

They use nothing a failure detector should rely on, so a method that does not beat them in a cell
is measuring something else: `episode_length` wins whenever failures simply run longer (rollouts
that stop at success), `random` shows the chance level of the same protocol.
"""

from __future__ import annotations

import hashlib
from typing import Sequence

import numpy as np

from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector


@register_detector("episode_length")
class EpisodeLength(Detector):
    """Score = number of steps elapsed since reset."""

    is_sanity = True

    def fit(self, train: Sequence[Rollout]) -> None:
        pass

    def reset(self) -> None:
        self._t = 0

    def step(self, frame: Frame) -> float:
        self._t += 1
        return float(self._t)


@register_detector("random")
class RandomScore(Detector):
    """Score = a uniform number in [0, 1) derived from the frame's content and the seed.

    Hashing the content (rather than drawing from a generator) keeps batch scoring equal to
    streaming and independent across episodes, while staying unrelated to the outcome.
    """

    is_sanity = True

    def fit(self, train: Sequence[Rollout]) -> None:
        pass

    def reset(self) -> None:
        pass

    def step(self, frame: Frame) -> float:
        payload = frame.features if frame.features is not None else frame.image
        digest = hashlib.blake2b(np.ascontiguousarray(payload).tobytes(), digest_size=8,
                                 key=self.seed.to_bytes(8, "little", signed=True)).digest()
        return int.from_bytes(digest, "little") / 2**64
