"""What every scripted expert shares: a stage machine and pose-servo actions for OSC_POSE arms.

Orientation is read from `robot0_eef_quat_site` (the grip site, the frame OSC_POSE controls), not
robomimic's `robot0_eef_quat`, which is the hand body's frame and differs by a fixed rotation.
"""

from __future__ import annotations

import numpy as np

from fgbench.envs import import_robosuite

import_robosuite()  # quietly, before robosuite's own modules
from robosuite.utils import transform_utils as T  # noqa: E402

# OSC_POSE scaling of robosuite's BASIC controller: action 1.0 = 5 cm / 0.5 rad of set-point motion.
POS_SCALE = 0.05
ROT_SCALE = 0.5
GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0

# Panda hand pointing straight down, at its reset yaw: eef x = +y world, eef y = +x world, z = -z.
TOP_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(quat_xyzw: np.ndarray) -> float:
    m = T.quat2mat(quat_xyzw)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def wrap_to(angle: float, period: float) -> float:
    """angle modulo `period`, in [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


def top_down_grasp(yaw: float, symmetry: float) -> np.ndarray:
    """Top-down hand whose fingers close across an object of yaw `yaw` with rotational `symmetry`,
    turning the wrist as little as possible."""
    return rot_z(wrap_to(yaw, symmetry)) @ TOP_DOWN


def carry_target(eef_pos, eef_rot, obj_point, obj_rot, point_target, obj_rot_target):
    """Eef pose that puts a held object's point at `point_target` with orientation `obj_rot_target`,
    assuming the grasp stays rigid (recompute every step)."""
    rot = obj_rot_target @ obj_rot.T @ eef_rot
    return np.asarray(eef_pos) + (np.asarray(point_target) - obj_point), rot


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle taking `current` to `target`."""
    return T.quat2axisangle(T.mat2quat(target @ current.T))


def servo(eef_pos, eef_quat, target_pos, target_rot, gripper, *, base_rot=np.eye(3), pos_gain=10.0,
          rot_gain=1.0, max_rot=1.0) -> np.ndarray:
    """One arm's 7-d action moving the eef towards (target_pos, target_rot).

    Position: gain per metre of error, clipped per axis to the action range. Orientation: the
    world error in units of the controller's 0.5 rad, capped by its norm so the axis is kept.
    Both are expressed in the robot base frame, which is what OSC_POSE expects.
    """
    dpos = np.clip(pos_gain * (np.asarray(target_pos) - eef_pos), -1.0, 1.0)
    drot = rot_gain * rotation_error(target_rot, T.quat2mat(eef_quat)) / ROT_SCALE
    norm = np.linalg.norm(drot)
    if norm > max_rot:
        drot *= max_rot / norm
    return np.concatenate([base_rot.T @ dpos, base_rot.T @ drot, [gripper]])


class Expert:
    """A stage machine: `act(raw_obs)` returns the action; stages advance on their own conditions."""

    INTEGRAL_GAIN = 1.5  # per metre-step: removes the steady-state offset a P-only servo keeps
    INTEGRAL_ZONE = 0.03  # m: integrate only close to the target (no wind-up during long moves)

    def __init__(self, env):
        self.env = env
        self.stage = 0
        self.stage_steps = 0
        self._integral: dict[str, np.ndarray] = {}

    def next_stage(self) -> None:
        self.stage += 1
        self.stage_steps = 0
        self._integral.clear()

    def move(self, eef_pos, eef_quat, target_pos, target_rot, gripper, *, arm="right", **kwargs) -> np.ndarray:
        """`servo` plus an integral term on the position error, reset at every stage change."""
        error = np.asarray(target_pos) - eef_pos
        acc = self._integral.setdefault(arm, np.zeros(3))
        if np.linalg.norm(error) < self.INTEGRAL_ZONE:
            acc += error
        return servo(eef_pos, eef_quat, np.asarray(target_pos) + self.INTEGRAL_GAIN * acc, target_rot, gripper,
                     **kwargs)

    def act(self, obs: dict) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def __call__(self, obs: dict) -> np.ndarray:
        action = self.act(obs)
        self.stage_steps += 1
        return action
