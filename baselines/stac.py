"""Sentinel's STAC (Agia et al., CoRL 2024, "Unpacking Failure Modes of Generative Policies:
Runtime Monitoring of Consistency and Progress"): statistical temporal action consistency.

A policy that predicts a chunk of k actions at every step predicts each coming step several
times. While it behaves as in training, consecutive chunks agree where they overlap; when it
drifts out of its data, or hesitates between modes, they stop agreeing. STAC measures, at each
step t, the discrepancy between the chunk predicted at t - 1 (its steps t .. t + k - 2) and the
chunk predicted at t (its first k - 1 steps), and scores the episode so far by the cumulative sum
of these discrepancies (Sentinel's `cum_score`); the threshold is calibrated on successes like
every other detector's. Gripper commands are left out (Sentinel filters them too: a binary command
that switches a step earlier or later in two predictions is not an inconsistency of the motion).

What differs from Sentinel: its diffusion policies are stochastic, and STAC compares the
distributions of a batch of sampled chunks at two query times by MMD (RBF kernel); it queries
every `exec_horizon` steps. fgbench's chunked policies (`action_chunk` > 1, fgbench.policy) are
deterministic and query every step (ACT's temporal ensemble), so each time holds one sample: with
`error = "mmd"` (default) the discrepancy is the MMD of two single samples with Sentinel's kernel
exp(-gamma ||x - y||^2) on the flattened overlap, 2 - 2 exp(-gamma ||x - y||^2); `error = "mse"`
is Sentinel's deterministic variant (`mse_all`: mean squared difference, rotations kept).
Nothing is learnt: `fit` only reads which action dims command grippers. Policies that predict one
action per step get a *not applicable* row (fgbench.protocols.common.not_run_reason).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from fgbench.baselines._features import training_successes
from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector
from fgbench.errors import FgbenchError

ERRORS = ("mmd", "mse")
# error: the discrepancy of two predictions of the same steps; gamma: the MMD kernel's (Sentinel's
# mmd_rbf_all_1.0); cumulative: score the running sum (Sentinel) or each step's discrepancy alone
DEFAULTS = {"error": "mmd", "gamma": 1.0, "cumulative": True, "ignore_gripper": True}


@register_detector("stac")
class STAC(Detector):
    consumes = "action_chunks"

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed, **config)
        unknown = sorted(set(config) - set(DEFAULTS))
        if unknown:
            raise FgbenchError(f"stac: unknown config {unknown}; it takes {', '.join(DEFAULTS)}")
        c = {**DEFAULTS, **config}
        if c["error"] not in ERRORS:
            raise FgbenchError(f"stac: error {c['error']!r} unknown; choose from {ERRORS}")
        if not float(c["gamma"]) > 0:
            raise FgbenchError(f"stac: gamma must be > 0 (got {c['gamma']!r})")
        self.error, self.gamma = c["error"], float(c["gamma"])
        self.cumulative, self.ignore_gripper = bool(c["cumulative"]), bool(c["ignore_gripper"])
        self._kept: np.ndarray | None = None  # the action dims compared; set by fit
        self.reset()

    def fit(self, train: Sequence[Rollout]) -> None:
        successes = training_successes(self.name, train)
        chunks = [r.action_chunks for r in successes]
        if any(c is None for c in chunks):
            raise FgbenchError(f"{self.name} compares action chunks, and these rollouts record none: roll out a "
                               "policy with action_chunk > 1")
        shapes = sorted({c.shape[1:] for c in chunks})
        if len(shapes) != 1 or shapes[0][0] < 2:
            raise FgbenchError(f"{self.name} needs chunks of one shape (k >= 2, A) in every training rollout, "
                               f"got {shapes}")
        self._chunk_shape = shapes[0]
        grippers = set()
        if self.ignore_gripper:
            recorded = {r.gripper_dims for r in successes}
            if None in recorded or len(recorded) != 1:
                raise FgbenchError(f"{self.name} leaves gripper commands out, and these rollouts do not all "
                                   "record the same gripper_dims: set ignore_gripper = false")
            grippers = set(recorded.pop())
        self._kept = np.array([d for d in range(self._chunk_shape[1]) if d not in grippers], dtype=np.int64)

    def reset(self) -> None:
        self._previous: np.ndarray | None = None
        self._total = 0.0

    def step(self, frame: Frame) -> float:
        if self._kept is None:
            raise FgbenchError(f"{self.name} is not fitted: call fit() before scoring")
        if frame.action_chunk is None or frame.action_chunk.shape != self._chunk_shape:
            got = None if frame.action_chunk is None else frame.action_chunk.shape
            raise FgbenchError(f"{self.name} was fitted on action chunks of shape {self._chunk_shape}, frame "
                               f"{frame.t} has {got}; score rollouts of the policy it was fitted on")
        chunk = np.asarray(frame.action_chunk, dtype=np.float64)[:, self._kept]
        error = 0.0 if self._previous is None else self._discrepancy(self._previous[1:], chunk[:-1])
        self._previous = chunk
        self._total += error
        return self._total if self.cumulative else error

    def _discrepancy(self, earlier: np.ndarray, later: np.ndarray) -> float:
        """Between two predictions (k - 1, dims) of the same steps."""
        if self.error == "mse":
            return float(np.mean((earlier - later) ** 2))
        return float(2.0 - 2.0 * np.exp(-self.gamma * np.sum((earlier - later) ** 2)))
