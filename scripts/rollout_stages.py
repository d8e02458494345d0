"""How far a task's rollouts get: replay the MuJoCo states a rollout file stores, count the stages.

    .venv/bin/python scripts/rollout_stages.py .fgbench_cache/rollouts/transport-low_dim-in_domain-*.hdf5

Works for transport and tool_hang (the task is read from the file name). A stage counts when any
replayed step reaches it: an object raised 5 cm above where it started, or robosuite's own checks
(bins, frame assembled, tool on frame). Every 5th step is replayed, so a stage reached only in the
last few steps can be missed; `success` is the rollout's own label.
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py

from fgbench.envs import make_env

RAISED = 0.05  # m above the object's first replayed height
EVERY = 5  # replay every EVERY-th stored state


def transport_stages(env) -> dict:
    t = env.transport
    return {"lid raised": t.lid_handle_pos[2], "hammer raised": t.payload_pos[2],
            "hammer in target bin": bool(t.payload_in_target_bin), "trash raised": t.trash_pos[2],
            "trash in trash bin": bool(t.trash_in_trash_bin)}


def tool_hang_stages(env) -> dict:
    z = lambda name: env.sim.data.body_xpos[env.obj_body_id[name]][2]
    return {"frame raised": z("frame"), "frame in stand": bool(env._check_frame_assembled()),
            "tool raised": z("tool"), "tool on frame": bool(env._check_tool_on_frame())}


STAGES = {"transport": transport_stages, "tool_hang": tool_hang_stages}


def count_stages(path: Path) -> tuple[int, dict]:
    task = next((t for t in STAGES if path.name.startswith(t + "-")), None)
    if task is None:
        raise SystemExit(f"{path.name}: not a rollout file of {sorted(STAGES)} (its name starts with the task)")
    task_env = make_env(task)
    task_env.reset(seed=0)
    env, read = task_env.env, STAGES[task]
    counts: dict = {}
    with h5py.File(path, "r") as f:
        episodes = list(f["data"].values())
        for episode in episodes:
            reached, start = {}, None
            for state in episode["states"][()][::EVERY]:
                env.sim.set_state_from_flattened(state)
                env.sim.forward()
                values = read(env)
                start = start or values
                for name, v in values.items():  # heights become "raised" flags, checks stay flags
                    hit = v if isinstance(v, bool) else v > start[name] + RAISED
                    reached[name] = reached.get(name, False) or hit
            reached["success"] = bool(episode["success"][()].any())
            for name, hit in reached.items():
                counts[name] = counts.get(name, 0) + int(hit)
    return len(episodes), counts


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        n, counts = count_stages(Path(arg))
        print(f"{Path(arg).name}: {n} rollouts; " + ", ".join(f"{k} {v}" for k, v in counts.items()))
