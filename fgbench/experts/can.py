"""Can (PickPlace, one object): grasp the object from above, carry it high, drop it into its slot."""

from __future__ import annotations

import numpy as np

from fgbench.experts import EXPERTS
from fgbench.experts.base import GRIPPER_CLOSED, GRIPPER_OPEN, TOP_DOWN, Expert


@EXPERTS.register("can")
class PickPlaceExpert(Expert):
    CARRY_Z = 0.98  # above the bin walls, low enough for the arm to reach the far slots
    RELEASE_Z = 0.90

    def act(self, obs):
        env = self.env
        name = env.obj_to_use  # "Can" (or "Milk" etc. in OoD variants)
        eef, quat, obj = obs["robot0_eef_pos"], obs["robot0_eef_quat_site"], obs[f"{name}_pos"]
        goal_xy = env.target_bin_placements[env.object_id][:2]
        if self.stage == 0:  # hover above the object
            target = obj + [0, 0, 0.08]
            if np.linalg.norm(target - eef) < 0.01 or self.stage_steps > 60:
                self.next_stage()
            return self.move(eef, quat, target, TOP_DOWN, GRIPPER_OPEN)
        if self.stage == 1:  # descend to its centre
            target = obj + [0, 0, 0.0]
            if abs(target[2] - eef[2]) < 0.01 or self.stage_steps > 40:
                self.next_stage()
            return self.move(eef, quat, target, TOP_DOWN, GRIPPER_OPEN)
        if self.stage == 2:  # close
            if self.stage_steps >= 10:
                self.next_stage()
            return self.move(eef, quat, eef, TOP_DOWN, GRIPPER_CLOSED)
        if self.stage == 3:  # lift straight up
            target = np.array([eef[0], eef[1], self.CARRY_Z])
            if abs(eef[2] - self.CARRY_Z) < 0.02:
                self.next_stage()
            return self.move(eef, quat, target, TOP_DOWN, GRIPPER_CLOSED)
        if self.stage == 4:  # carry over the slot
            target = np.array([*goal_xy, self.CARRY_Z])
            if np.linalg.norm(target[:2] - eef[:2]) < 0.02 or self.stage_steps > 80:
                self.next_stage()
            return self.move(eef, quat, target, TOP_DOWN, GRIPPER_CLOSED, pos_gain=20.0)
        if self.stage == 5:  # lower into the bin
            target = np.array([*goal_xy, self.RELEASE_Z])
            if abs(eef[2] - self.RELEASE_Z) < 0.01 or self.stage_steps > 60:
                self.next_stage()
            return self.move(eef, quat, target, TOP_DOWN, GRIPPER_CLOSED)
        if self.stage == 6:  # release
            if self.stage_steps >= 10:
                self.next_stage()
            return self.move(eef, quat, eef, TOP_DOWN, GRIPPER_OPEN)
        # move away: success needs the gripper clear of the object
        return self.move(eef, quat, np.array([*goal_xy, self.CARRY_Z]), TOP_DOWN, GRIPPER_OPEN)
