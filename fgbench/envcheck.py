"""`fgbench env-check`: versions, rendering back-end, and a short seeded run of every variant."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from fgbench.envs import make_env


@dataclass
class VariantCheck:
    task: str
    variant: str
    modality: str
    ok: bool
    ms_per_step: float = float("nan")
    error: str = ""


def check_variant(task: str, variant: str, modality: str, steps: int = 5, seed: int = 0) -> VariantCheck:
    """Build the env, reset it twice with one seed (must agree), and take `steps` zero actions."""
    try:
        with make_env(task, variant, modality) as env:
            first = env.get_state() if env.reset(seed) is not None else None
            obs = env.reset(seed)
            if not np.array_equal(first, env.get_state()):
                return VariantCheck(task, variant, modality, False, error="same seed gave different initial states")
            for key in env.modality.obs_keys:
                if not np.all(np.isfinite(obs[key])):
                    return VariantCheck(task, variant, modality, False, error=f"non-finite observation {key}")
            for cam in env.cameras:
                if obs[f"{cam}_image"].std() == 0:
                    return VariantCheck(task, variant, modality, False, error=f"blank image from camera {cam}")
            env.step(np.zeros(env.action_dim))  # first step pays one-off JIT/allocation costs
            start = time.perf_counter()
            for _ in range(steps):
                env.step(np.zeros(env.action_dim))
            ms = (time.perf_counter() - start) * 1000 / max(steps, 1)
        return VariantCheck(task, variant, modality, True, ms)
    except Exception as exc:  # reported per variant; env-check keeps going
        return VariantCheck(task, variant, modality, False, error=f"{type(exc).__name__}: {exc}")
