"""Transport (TwoArmTransport, two opposed Pandas): robot0 (on the start-bin side, y < 0) uncovers the
hammer and hands it over; robot1 (on the bin side, y > 0) throws the trash away and puts the hammer
into the target bin. Each arm runs its own stage machine; they meet at the hand-over.

robot0: lid_hover, lid_descend, lid_close, lid_lift, lid_aside, lid_lower, lid_open, lid_rise
        (lift the lid by its handle, set it down on the free half of the table, rise straight up);
        ham_hover, ham_descend, ham_close, ham_lift, present (grasp the handle top-down near the
        hammer's centre of mass, carry it to the hand-over point between the tables while turning
        the hand +90 deg and leaning it forward, so the handle runs along x); give_open, give_rise,
        retreat (once robot1 holds it: open fully, back off along the approach axis, move away).
robot1: trash_hover, trash_descend, trash_close, trash_lift, trash_carry, trash_open (cube from the
        target bin into the trash bin); to_turn, turn, wait (turn the hand for the hand-over in the
        middle of the workspace, then wait behind its grip point); take_hover, take_descend,
        take_close, take_hold (grasp the handle's other half, on the far side of the centre from
        robot0's hand, and hold still until robot0 has let go and backed off); pull, carry, lower,
        drop, leave (draw the hammer back towards its base, carry it over the target bin, lower it,
        open, rise).

The hammer's handle is its body z axis (head at +z). It lies flat with its head towards +y or -y
(in-domain either; OoD -y); robot0's grasp turns the wrist by at most 30 deg either way, and turning
the hand +90 deg to the hand-over then points the head to -x or +x, robot1 taking the other end.
`stage` is "robot0_stage|robot1_stage".
"""

from __future__ import annotations

import numpy as np

from fgbench.experts import EXPERTS
from fgbench.experts.base import (GRIPPER_CLOSED, GRIPPER_OPEN, TOP_DOWN, T, Expert, rot_z, rotation_error,
                                  top_down_grasp, yaw_of)

GRIP0 = 0.075  # m from the handle centre towards the head where robot0 grips: near the hammer's centre
#               of mass (0.059), so it does not pivot in the fingers; the head starts at 0.10
GRIP1 = 0.035  # m from the handle centre away from the head where robot1 grips: as near the centre of
#               mass as the 0.11 m the two hands need allows (further out, the hammer pivoted down
#               in its fingers and fell)
HAMMER_MID = 0.0175  # m from the handle centre towards the head: middle of the hammer's 0.235 m length
HANDOVER = np.array([0.0, 0.0, 1.05])  # hammer centre at the hand-over: midway between the bases, at
#                                         about shoulder height, where a top-down hand reaches furthest
GIVE_YAW = np.pi / 2  # both hands at the hand-over: turned +90 deg from their reset yaw, so the handle
#                       runs along x, the hands sit side by side and the wrists stay ~0.8 rad from limits
HOVER = 0.07  # m above a grasp point before descending
CLEAR_Z = 1.01  # lowest hover height over a bin: fingertips above its walls (top at ~0.96)
TURN_POINT = np.array([0.0, 0.30, 1.10])  # where robot1 turns its hand after the trash: mid-workspace
#                                          (turning folded up over the trash bin jammed its wrist)
GIVE_PITCH = np.radians(30)  # both hands at the hand-over lean forward (wrist back over the own base):
#                              top-down, the two wrists met above the handle and the arms were stretched
#                              almost straight, where OSC_POSE stalls
WAIT_BACK = 0.15  # m robot1 waits back along its approach axis from its grip: clear of robot0 and the hammer
LID_CARRY_Z = 1.06  # eef height carrying the lid: its plate clears the start bin's walls
LID_ASIDE_DX = -0.40  # m: the lid goes to the other (empty) half of robot0's table
LID_DOWN_Z = 0.86  # eef height releasing the lid: its handle rests at ~0.825 on the table
TRASH_CARRY_Z = 1.02  # eef height carrying the cube: above the bin walls (top ~0.96)
HAMMER_CARRY_Z = 1.05  # hammer-axis height carrying it: its lowest point clears the bin walls
HAMMER_DROP_Z = 0.88  # hammer-axis height at release: a few cm above the target bin's floor
PULL_BACK = 0.20  # m robot1 draws the hammer back towards its base before carrying it sideways
OPEN_QPOS = 0.036  # finger joint position counted as open (fully open: 0.04)
GIVE_RISE = 0.12  # m robot0 backs off along its approach axis after letting go (retreating sideways
#                    dragged the hammer along)
INTEGRAL_MAX = 0.02  # m-steps: caps the servo's integral (unbounded, it wound up at the reach limit)


class _Arm:
    """One robot's stage machine and frames."""

    def __init__(self, prefix: str, base_rot: np.ndarray, stage: str):
        self.prefix = prefix
        self.base_rot = base_rot
        self.base_yaw = float(np.arctan2(base_rot[1, 0], base_rot[0, 0]))
        self.stage = stage
        self.steps = 0
        self.hold = None  # a position kept across steps (e.g. where a grasp closed)

    def hand(self, yaw: float, symmetry: float, prefer: float = 0.0) -> np.ndarray:
        """Top-down hand whose fingers close across an object of world yaw `yaw` (along its y axis),
        turned as close as the object's symmetry allows to `prefer` from this robot's reset yaw."""
        return rot_z(self.base_yaw + prefer) @ top_down_grasp(yaw - self.base_yaw - prefer, symmetry)

    def pitched(self, rot: np.ndarray, angle: float) -> np.ndarray:
        """`rot` leaned forward by `angle`: its approach axis tilts away from this robot's base."""
        axis = np.cross(self.base_rot[:, 0], [0.0, 0.0, 1.0])
        return T.quat2mat(T.axisangle2quat(axis * angle)) @ rot

    def give_rot(self) -> np.ndarray:
        """Hand pose at the hand-over: fingers across a handle along x, leaning forward."""
        return self.pitched(rot_z(self.base_yaw + GIVE_YAW) @ TOP_DOWN, GIVE_PITCH)


def _above(point) -> np.ndarray:
    """Hover point above `point`, high enough to clear the bin walls."""
    return np.array([point[0], point[1], max(point[2] + HOVER, CLEAR_Z)])


def _hammer(obs):
    """Handle centre, handle axis (towards the head), and the grip points of robot0 and robot1."""
    c = np.asarray(obs["payload_pos"])
    u = T.quat2mat(obs["payload_quat"])[:, 2]
    return c, u, c + GRIP0 * u, c - GRIP1 * u


def _handle_yaw(u) -> float:
    return float(np.arctan2(u[1], u[0]))


@EXPERTS.register("transport")
class TransportExpert(Expert):
    def __init__(self, env):
        super().__init__(env)
        sim = env.sim
        rots = [sim.data.body_xmat[sim.model.body_name2id(r.robot_model.root_body)].reshape(3, 3).copy()
                for r in env.robots]
        self.r0 = _Arm("robot0", rots[0], "lid_hover")
        self.r1 = _Arm("robot1", rots[1], "trash_hover")
        self.presented = False  # robot0 holds the hammer still at the hand-over point
        self.held_rot = None  # robot1's hand orientation from its grasp of the hammer on
        self.stage = self._stage_name()

    def _stage_name(self) -> str:
        return f"{self.r0.stage}|{self.r1.stage}"

    def _goto(self, arm: _Arm, stage: str, hold=None) -> None:
        arm.stage, arm.steps = stage, 0
        if hold is not None:
            arm.hold = np.array(hold, dtype=float)
        self._integral.pop(arm.prefix, None)

    def _move(self, arm: _Arm, obs, target_pos, target_rot, gripper, **kw) -> np.ndarray:
        eef, quat = obs[f"{arm.prefix}_eef_pos"], obs[f"{arm.prefix}_eef_quat_site"]
        action = self.move(eef, quat, target_pos, target_rot, gripper, arm=arm.prefix, base_rot=arm.base_rot, **kw)
        acc = self._integral[arm.prefix]
        norm = np.linalg.norm(acc)
        if norm > INTEGRAL_MAX:
            acc *= INTEGRAL_MAX / norm
        return action

    def _carry(self, arm: _Arm, obs, point, point_target, rot, gripper=GRIPPER_CLOSED, **kw) -> np.ndarray:
        """Move the eef so that a held object's `point` reaches `point_target`, hand turning to `rot`."""
        eef = obs[f"{arm.prefix}_eef_pos"]
        return self._move(arm, obs, np.asarray(eef) + (np.asarray(point_target) - point), rot, gripper, **kw)

    def act(self, obs):
        actions = []
        for arm, policy in ((self.r0, self._robot0), (self.r1, self._robot1)):
            stage = arm.stage
            actions.append(policy(obs))
            if arm.stage == stage:  # a stage entered this step starts at steps == 0 on the next one
                arm.steps += 1
        self.stage = self._stage_name()
        return np.concatenate(actions)

    # ------------------------------------------------------------------ robot0
    def _robot0(self, obs):
        arm, s = self.r0, self.r0.stage
        eef, quat = obs["robot0_eef_pos"], obs["robot0_eef_quat_site"]
        here = T.quat2mat(quat)
        handle = np.asarray(obs["lid_handle_pos"])
        # lid handle: thin along the lid's x axis, so the fingers close along it
        lid_rot = arm.hand(yaw_of(obs["lid_handle_quat"]) + np.pi / 2, np.pi)
        if s == "lid_hover":
            target = _above(handle)
            if np.linalg.norm(target - eef) < 0.01 or arm.steps > 50:
                self._goto(arm, "lid_descend")
            return self._move(arm, obs, target, lid_rot, GRIPPER_OPEN)
        if s == "lid_descend":
            target = handle + [0, 0, 0.002]  # fingertips (~1.2 cm below the grip site) just above the lid
            if abs(target[2] - eef[2]) < 0.005 or arm.steps > 40:
                self._goto(arm, "lid_close", hold=eef)
            return self._move(arm, obs, target, lid_rot, GRIPPER_OPEN)
        if s == "lid_close":
            if arm.steps >= 8:
                self._goto(arm, "lid_lift", hold=[eef[0], eef[1], LID_CARRY_Z])
            return self._move(arm, obs, arm.hold, lid_rot, GRIPPER_CLOSED)
        if s == "lid_lift":
            if eef[2] > LID_CARRY_Z - 0.02 or arm.steps > 40:
                self._goto(arm, "lid_aside", hold=arm.hold + [LID_ASIDE_DX, 0, 0])
            return self._move(arm, obs, arm.hold, lid_rot, GRIPPER_CLOSED)
        if s == "lid_aside":
            if np.linalg.norm(arm.hold[:2] - eef[:2]) < 0.02 or arm.steps > 60:
                self._goto(arm, "lid_lower", hold=[arm.hold[0], arm.hold[1], LID_DOWN_Z])
            return self._move(arm, obs, arm.hold, lid_rot, GRIPPER_CLOSED)
        if s == "lid_lower":
            if eef[2] < LID_DOWN_Z + 0.01 or arm.steps > 40:
                self._goto(arm, "lid_open", hold=eef)
            return self._move(arm, obs, arm.hold, lid_rot, GRIPPER_CLOSED)
        if s == "lid_open":
            if arm.steps >= 8:
                self._goto(arm, "lid_rise", hold=arm.hold + [0, 0, 0.10])
            return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)
        if s == "lid_rise":  # straight up first: moving sideways at once drags the lid back with the fingers
            if eef[2] > arm.hold[2] - 0.03 or arm.steps > 30:
                self._goto(arm, "ham_hover")
            return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)

        c, u, grip0, _ = _hammer(obs)
        ham_rot = arm.hand(_handle_yaw(u), np.pi)  # fingers across the handle, wrist turned <= 30 deg
        give_rot = arm.give_rot()
        if s == "ham_hover":
            target = _above(grip0)
            if np.linalg.norm(target - eef) < 0.01 or arm.steps > 70:
                self._goto(arm, "ham_descend")
            return self._move(arm, obs, target, ham_rot, GRIPPER_OPEN)
        if s == "ham_descend":
            target = grip0 + [0, 0, 0.002]  # on the handle axis: fingertips stop just above the bin floor
            if abs(target[2] - eef[2]) < 0.005 or arm.steps > 50:
                self._goto(arm, "ham_close", hold=eef)
            return self._move(arm, obs, target, ham_rot, GRIPPER_OPEN)
        if s == "ham_close":
            if arm.steps >= 10:
                self._goto(arm, "ham_lift", hold=[eef[0], eef[1], HAMMER_CARRY_Z])
            return self._move(arm, obs, arm.hold, ham_rot, GRIPPER_CLOSED)
        if s == "ham_lift":
            if eef[2] > HAMMER_CARRY_Z - 0.03 or arm.steps > 40:
                self._goto(arm, "present")
            return self._move(arm, obs, arm.hold, here, GRIPPER_CLOSED)
        if s == "present":  # turn the handle onto x while carrying its centre to the hand-over point
            settled = np.linalg.norm(c - HANDOVER) < 0.012 and np.linalg.norm(rotation_error(give_rot, here)) < 0.08
            self.presented = settled or arm.steps > 100
            if self.r1.stage == "take_hold":
                self._goto(arm, "give_open", hold=eef)
            return self._carry(arm, obs, c, HANDOVER, give_rot)
        if s == "give_open":  # wide open before backing off: half-open fingers dragged the hammer along
            if obs["robot0_gripper_qpos"][0] > OPEN_QPOS or arm.steps > 25:
                self._goto(arm, "give_rise", hold=arm.hold - GIVE_RISE * here[:, 2])
            return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)
        if s == "give_rise":
            if eef[2] > arm.hold[2] - 0.02 or arm.steps > 30:
                self._goto(arm, "retreat", hold=[arm.hold[0], -0.35, arm.hold[2]])
            return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)
        return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)  # retreat: back over its own table

    # ------------------------------------------------------------------ robot1
    def _robot1(self, obs):
        arm, s = self.r1, self.r1.stage
        eef, quat = obs["robot1_eef_pos"], obs["robot1_eef_quat_site"]
        here = T.quat2mat(quat)
        trash = np.asarray(obs["trash_pos"])
        trash_rot = arm.hand(yaw_of(obs["trash_quat"]), np.pi / 2)  # a cube: any pair of faces
        if s == "trash_hover":
            target = _above(trash)
            if np.linalg.norm(target - eef) < 0.01 or arm.steps > 50:
                self._goto(arm, "trash_descend")
            return self._move(arm, obs, target, trash_rot, GRIPPER_OPEN)
        if s == "trash_descend":
            target = trash + [0, 0, 0.003]  # fingertips (~1.2 cm below the grip site) clear of the floor
            if np.linalg.norm(target - eef) < 0.006 or arm.steps > 50:
                self._goto(arm, "trash_close", hold=target)
            return self._move(arm, obs, target, trash_rot, GRIPPER_OPEN)
        if s == "trash_close":
            if arm.steps >= 8:
                self._goto(arm, "trash_lift", hold=[eef[0], eef[1], TRASH_CARRY_Z])
            return self._move(arm, obs, arm.hold, trash_rot, GRIPPER_CLOSED)
        if s == "trash_lift":
            if eef[2] > TRASH_CARRY_Z - 0.03 or arm.steps > 40:
                goal = np.asarray(obs["trash_bin_pos"])
                self._goto(arm, "trash_carry", hold=[goal[0], goal[1], TRASH_CARRY_Z])
            return self._move(arm, obs, arm.hold, here, GRIPPER_CLOSED)
        if s == "trash_carry":
            if np.linalg.norm(arm.hold[:2] - eef[:2]) < 0.02 or arm.steps > 60:
                self._goto(arm, "trash_open", hold=eef)
            return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN if arm.steps > 60 else GRIPPER_CLOSED)
        if s == "trash_open":
            if arm.steps >= 8:
                self._goto(arm, "to_turn", hold=TURN_POINT)
            return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)
        if s == "to_turn":
            if np.linalg.norm(arm.hold - eef) < 0.03 or arm.steps > 40:
                self._goto(arm, "turn")
            return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)

        c, u, _, grip1 = _hammer(obs)
        give_rot = arm.give_rot()
        if s == "turn":  # turn the hand for the hand-over, in place
            if np.linalg.norm(rotation_error(give_rot, here)) < 0.1 or arm.steps > 40:
                self._goto(arm, "wait")
            return self._move(arm, obs, arm.hold, give_rot, GRIPPER_OPEN)
        if s == "wait":  # near where its grip will be once robot0 has turned the handle onto x
            # robot0 turns its hand +90 deg, which points the head to -x when it starts towards +y
            head_x = -np.sign(u[1]) if self.r0.stage != "present" else np.sign(u[0])
            target = HANDOVER + [-head_x * GRIP1, 0, 0] - WAIT_BACK * give_rot[:, 2]
            if self.r0.stage == "present" and self.presented:
                self._goto(arm, "take_hover")
            return self._move(arm, obs, target, give_rot, GRIPPER_OPEN)
        take_rot = arm.pitched(arm.hand(_handle_yaw(u), np.pi, prefer=GIVE_YAW), GIVE_PITCH)
        approach = take_rot[:, 2]
        held_rot = self.held_rot
        if s == "take_hover":
            target = grip1 - HOVER * approach
            if np.linalg.norm(target - eef) < 0.01 or arm.steps > 40:
                self._goto(arm, "take_descend")
            return self._move(arm, obs, target, take_rot, GRIPPER_OPEN)
        if s == "take_descend":
            target = grip1 + 0.004 * approach  # a little past the axis: a grasp high on the handle slipped
            if np.linalg.norm(target - eef) < 0.005 or arm.steps > 40:
                self._goto(arm, "take_close", hold=target)
                self.held_rot = take_rot  # kept until the release: the hammer turns with the hand
            return self._move(arm, obs, target, take_rot, GRIPPER_OPEN)
        if s == "take_close":
            if arm.steps >= 10:
                self._goto(arm, "take_hold")
            return self._move(arm, obs, arm.hold, held_rot, GRIPPER_CLOSED)
        if s == "take_hold":  # keep still until robot0 has let go and risen clear
            if self.r0.stage == "retreat":
                self._goto(arm, "pull", hold=arm.hold + [0, PULL_BACK, 0])
            return self._move(arm, obs, arm.hold, held_rot, GRIPPER_CLOSED)
        if s == "pull":  # straight back towards the own base first: the arm is almost straight here, and
            # moving sideways at once stretched it into the elbow's limit, where it stuck
            if np.linalg.norm(arm.hold - eef) < 0.03 or arm.steps > 50:
                self._goto(arm, "carry")
            return self._move(arm, obs, arm.hold, held_rot, GRIPPER_CLOSED, pos_gain=4.0)
        mid = c + HAMMER_MID * u
        goal = np.asarray(obs["target_bin_pos"])
        if s == "carry":
            target = np.array([goal[0], goal[1], HAMMER_CARRY_Z])
            if np.linalg.norm(target[:2] - mid[:2]) < 0.015 or arm.steps > 80:
                self._goto(arm, "lower")
            return self._carry(arm, obs, mid, target, held_rot)
        if s == "lower":
            target = np.array([goal[0], goal[1], HAMMER_DROP_Z])
            if mid[2] < HAMMER_DROP_Z + 0.01 or arm.steps > 50:
                self._goto(arm, "drop", hold=eef)
            return self._carry(arm, obs, mid, target, held_rot)
        if s == "drop":
            if arm.steps >= 10:
                self._goto(arm, "leave", hold=eef + [0, 0, 0.15])
            return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)
        return self._move(arm, obs, arm.hold, here, GRIPPER_OPEN)  # leave: straight up
