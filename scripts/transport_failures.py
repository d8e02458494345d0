"""Where the hammer is at the end of transport rollouts that raised it but failed.

    .venv/bin/python scripts/transport_failures.py .fgbench_cache/rollouts/transport-low_dim-in_domain-*.hdf5

Replays every 5th stored MuJoCo state of each failed rollout whose hammer rose 5 cm above its
start, and sorts the last state: `held at the hand-over` (the hammer within 10 cm of the table
centre's hand-over point x, y = 0, 0 and above 0.95 m), `held over the target bin` (within 10 cm
of x, y = -0.2, 0.4, still in robot1's gripper), `dropped` (below 0.5 m) or `other`; it also
prints each rollout's last hammer position and its distance to each arm's gripper.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import h5py
import numpy as np

from fgbench.envs import make_env

EVERY, RAISED, NEAR = 5, 0.05, 0.10  # replay stride; "raised" height; "near" a point or gripper (m)
HAND_OVER, OVER_TARGET = np.array([0.0, 0.0]), np.array([-0.2, 0.4])


def where(p: np.ndarray, d1: float) -> str:
    if p[2] < 0.5:
        return "dropped"
    if np.linalg.norm(p[:2] - HAND_OVER) < NEAR and p[2] > 0.95:
        return "held at the hand-over"
    if np.linalg.norm(p[:2] - OVER_TARGET) < NEAR and d1 < NEAR:
        return "held over the target bin"
    return "other"


def classify(path: Path) -> Counter:
    task_env = make_env("transport")
    task_env.reset(seed=0)
    env = task_env.env
    grippers = [robot.eef_site_id["right"] for robot in env.robots]
    kinds: Counter = Counter()
    with h5py.File(path, "r") as f:
        for name, episode in f["data"].items():
            if episode["success"][()].any():
                continue
            heights = []
            for state in episode["states"][()][::EVERY]:
                env.sim.set_state_from_flattened(state)
                env.sim.forward()
                heights.append(env.transport.payload_pos[2])
            if max(heights) < heights[0] + RAISED:
                kinds["never raised"] += 1
                continue
            env.sim.set_state_from_flattened(episode["states"][-1])
            env.sim.forward()
            p = np.array(env.transport.payload_pos)
            d0, d1 = (float(np.linalg.norm(p - env.sim.data.site_xpos[g])) for g in grippers)
            kind = where(p, d1)
            kinds[kind] += 1
            print(f"  {name}: hammer at {np.round(p, 2)}, {d0:.2f} m from robot0's gripper, {d1:.2f} m from "
                  f"robot1's: {kind}")
    return kinds


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(f"{Path(arg).name}: " + ", ".join(f"{k} {v}" for k, v in sorted(classify(Path(arg)).items())))
