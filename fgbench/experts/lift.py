"""Lift: grasp the cube top-down across two faces, then raise it."""

from __future__ import annotations

import numpy as np

from fgbench.experts import EXPERTS
from fgbench.experts.base import GRIPPER_CLOSED, GRIPPER_OPEN, Expert, top_down_grasp, yaw_of


@EXPERTS.register("lift")
class LiftExpert(Expert):
    HOVER = 0.06  # m above the cube before descending

    def act(self, obs):
        eef, quat, cube = obs["robot0_eef_pos"], obs["robot0_eef_quat_site"], obs["cube_pos"]
        if self.stage == 0:  # choose the grasp once: yaw of the cube modulo its 90 deg symmetry
            self.grasp_rot = top_down_grasp(yaw_of(obs["cube_quat"]), np.pi / 2)
            self.next_stage()
        if self.stage == 1:  # hover above
            target = cube + [0, 0, self.HOVER]
            if np.linalg.norm(target - eef) < 0.01 or self.stage_steps > 60:
                self.next_stage()
            return self.move(eef, quat, target, self.grasp_rot, GRIPPER_OPEN)
        if self.stage == 2:  # descend onto it
            target = cube + [0, 0, -0.005]
            if np.linalg.norm(target - eef) < 0.008 or self.stage_steps > 40:
                self.next_stage()
            return self.move(eef, quat, target, self.grasp_rot, GRIPPER_OPEN)
        if self.stage == 3:  # close
            if self.stage_steps >= 8:
                self.next_stage()
            return self.move(eef, quat, eef, self.grasp_rot, GRIPPER_CLOSED)
        # lift well above the 4 cm success height
        return self.move(eef, quat, eef + [0, 0, 0.05], self.grasp_rot, GRIPPER_CLOSED)
