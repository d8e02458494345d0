"""The one episode loop: a policy acting in an environment under at most one disturbance.

Rollout collection (fgbench.rollout) and restart attempts (fgbench.protocols.restart) both run it,
so a recorded rollout and a monitored attempt with the same seed take the same steps. The policy
is reset first (a recurrent policy's state starts from zero); then, per step t:

    1. a displacement due at t happens first (the observations are refreshed),
    2. the policy acts on the observation: (action, h),
    3. `before_action(t, obs, action, h)` sees the step (records it, scores it) and may stop the
       episode there, before the action is executed (a monitor's alarm),
    4. the action is executed, with the disturbance's noise added while it lasts,
    5. `after_step(t, executed, reward, success)` sees the outcome and may stop the episode.

The loop needs only the small interfaces below, so its callers are tested without MuJoCo.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from fgbench.taskspec import DisturbanceSpec

NOISE_STREAM = 1  # the action noise's rng stream beside the env seed: independent of the env's own rng


class EpisodeEnv(Protocol):
    def step(self, action: np.ndarray) -> tuple[dict, float, bool]: ...  # -> (obs, reward, success)
    def displace(self, disturbance: DisturbanceSpec) -> dict: ...  # a "displace" disturbance, now


class EpisodePolicy(Protocol):
    def reset(self) -> None: ...  # a new episode: a recurrent policy's state starts from zero
    def act(self, obs: dict) -> tuple[np.ndarray, np.ndarray]: ...  # -> (action, h)
    @property
    def last_chunk(self) -> np.ndarray | None: ...  # the action chunk (k, A) act just predicted, if any


def noise_rng(seed: int) -> np.random.Generator:
    """The action noise of the episode whose env was reset with `seed`."""
    return np.random.default_rng([int(seed), NOISE_STREAM])


def executed_action(action: np.ndarray, disturbance: DisturbanceSpec | None, t: int,
                    rng: np.random.Generator) -> np.ndarray:
    """The action the robot executes at step t: the policy's, plus the disturbance's noise while it lasts."""
    d = disturbance
    if d is None or d.kind != "action_noise" or not d.start <= t < d.start + d.duration:
        return action
    executed = np.array(action, dtype=np.float64, copy=True)
    executed[list(d.dims)] += rng.normal(0.0, d.sigma, len(d.dims))
    return np.clip(executed, -1.0, 1.0)


def run_steps(env: EpisodeEnv, policy: EpisodePolicy, obs: dict, disturbance: DisturbanceSpec | None, seed: int,
              horizon: int,
              before_action: Callable[[int, dict, np.ndarray, np.ndarray], bool | None] | None = None,
              after_step: Callable[[int, np.ndarray, float, bool], bool | None] | None = None) -> int:
    """Run up to `horizon` steps from `obs` (the observation of the env just reset with `seed`);
    returns the number of actions executed. See the module docstring for the order within a step."""
    rng = noise_rng(seed)
    d = disturbance
    policy.reset()
    for t in range(horizon):
        if d is not None and d.kind == "displace" and t == d.start:
            obs = env.displace(d)
        action, h = policy.act(obs)
        if before_action is not None and before_action(t, obs, action, h):
            return t
        executed = executed_action(action, d, t, rng)
        obs, reward, success = env.step(executed)
        if after_step is not None and after_step(t, executed, reward, success):
            return t + 1
    return horizon
