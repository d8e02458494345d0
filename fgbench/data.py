"""In-memory rollouts: what every detector and protocol consumes.

A `Rollout` is one episode: per-step policy features f_t = [h_t, a_t], the raw observations the
policy saw, the detector camera's frames, a chunked policy's action chunks, its outcome, and the
typed facts a detector or protocol may read (`action_dim`, `gripper_dims`, `condition`,
`disturbance_start`, `seed`). Everything else the rollout file
recorded about the episode is in `meta`, which is provenance, not part of the detector contract.
Rollout files (robomimic-layout HDF5) load into these.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

IN_DOMAIN = "in_domain"  # the condition of a rollout under the task's own variant, undisturbed


@dataclass(frozen=True)
class Frame:
    """What a monitor sees at one control step."""

    t: int
    features: np.ndarray | None = None  # (K + A,) float32: policy hidden state and action
    obs: dict[str, np.ndarray] = field(default_factory=dict)  # low-dim observations by robomimic key
    image: np.ndarray | None = None  # (H, W, 3) uint8 frame of the task's detector camera
    action_chunk: np.ndarray | None = None  # (k, A): the actions a chunked policy predicted at t for t..t+k-1


@dataclass
class Rollout:
    features: np.ndarray  # (T, K + A) float32
    success: bool  # final task outcome: False = failure, the positive class for detection
    obs: dict[str, np.ndarray] = field(default_factory=dict)  # key -> (T, ...)
    frames: np.ndarray | None = None  # (T, H, W, 3) uint8
    first_success_step: int | None = None  # step index of first success, if any
    action_dim: int = 0  # A: the last A feature columns are the action, the first K the hidden state h
    condition: str = IN_DOMAIN  # the test condition it was collected under: "<variant>[+<disturbance>]"
    disturbance_start: int | None = None  # step at which an injected disturbance began, if any
    seed: int | None = None  # the episode's environment seed
    # (T, k, A) float32: each step's action chunk, if the policy predicts k > 1 actions per step
    action_chunks: np.ndarray | None = None
    gripper_dims: tuple[int, ...] | None = None  # the action dims that command grippers (None: not recorded)
    meta: dict = field(default_factory=dict)  # the rest of what the rollout file recorded (task, variant, ...)

    # not allowed in meta: one place each
    TYPED = ("action_dim", "condition", "disturbance_start", "seed", "gripper_dims")

    def __post_init__(self) -> None:
        self.features = np.asarray(self.features, dtype=np.float32)
        if self.features.ndim != 2:
            raise ValueError(f"features must be (T, D), got shape {self.features.shape}")
        if not 0 <= self.action_dim <= self.features.shape[1]:
            raise ValueError(f"action_dim {self.action_dim} does not fit {self.features.shape[1]}-d features")
        typed_in_meta = sorted(set(self.meta) & set(self.TYPED))
        if typed_in_meta:
            raise ValueError(f"{typed_in_meta} are Rollout fields, not meta keys: pass "
                             + ", ".join(f"{k}=..." for k in typed_in_meta))
        for key, value in self.obs.items():
            if len(value) != len(self):
                raise ValueError(f"obs[{key!r}] has {len(value)} steps, features have {len(self)}")
        if self.frames is not None and len(self.frames) != len(self):
            raise ValueError(f"frames have {len(self.frames)} steps, features have {len(self)}")
        if self.action_chunks is not None:
            self.action_chunks = np.asarray(self.action_chunks, dtype=np.float32)
            shape = self.action_chunks.shape
            if len(shape) != 3 or shape[0] != len(self) or shape[2] != self.action_dim:
                raise ValueError(f"action_chunks must be (T, k, A) = ({len(self)}, k, {self.action_dim}), "
                                 f"got shape {shape}")

    def __len__(self) -> int:
        return int(self.features.shape[0])

    @property
    def failed(self) -> bool:
        return not self.success

    @property
    def hidden_dim(self) -> int:
        """K, the width of the policy's hidden state h in features = [h, a]."""
        return int(self.features.shape[1]) - self.action_dim

    def frame(self, t: int) -> Frame:
        return Frame(
            t=t,
            features=self.features[t],
            obs={k: v[t] for k, v in self.obs.items()},
            image=None if self.frames is None else self.frames[t],
            action_chunk=None if self.action_chunks is None else self.action_chunks[t],
        )

    def frames_iter(self):
        for t in range(len(self)):
            yield self.frame(t)


def load_rollouts(path: str | Path, with_frames: bool = True) -> list[Rollout]:
    """Rollout file (written by fgbench.rollout.collect) -> in-memory Rollouts (features, obs, frames,
    outcome, metadata). Reads HDF5 only: no simulator or policy is imported."""
    from fgbench.hdf5io import read_dataset

    extra = ("features", "success", "action_chunks") + (("frames",) if with_frames else ())
    out = []
    for ep in read_dataset(path, extra_keys=extra):
        first = int(ep.attrs.get("first_success_step", -1))
        onset = int(ep.attrs.get("disturbance_start", -1))
        out.append(Rollout(
            features=ep.extra["features"],
            success=bool(ep.attrs["success"]),
            obs={k: v for k, v in ep.obs.items() if not k.endswith("_image")},
            frames=ep.extra.get("frames"),
            action_chunks=ep.extra.get("action_chunks"),
            gripper_dims=tuple(int(d) for d in ep.attrs["gripper_dims"]) if "gripper_dims" in ep.attrs else None,
            first_success_step=None if first < 0 else first,
            action_dim=int(ep.attrs["action_dim"]),
            condition=str(ep.attrs["condition"]),
            disturbance_start=None if onset < 0 else onset,
            seed=int(ep.attrs["seed"]),
            meta={k: v for k, v in ep.attrs.items() if k not in ("num_samples", "first_success_step", *Rollout.TYPED)},
        ))
    return out
