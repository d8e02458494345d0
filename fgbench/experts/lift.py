"""Lift: grasp the cube top-down across two faces, raise it and hold it there."""

from __future__ import annotations

import numpy as np

from fgbench.experts import EXPERTS
from fgbench.experts.base import GRIPPER_CLOSED, GRIPPER_OPEN, Expert, servo, top_down_grasp, yaw_of


@EXPERTS.register("lift")
class LiftExpert(Expert):
    HOVER = 0.06  # m above the cube before descending
    HOLD = 0.10  # m the grasped cube is raised (success needs 0.04) and then held, still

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
        # raise to a fixed height and hold: rollouts run to a fixed horizon, and demos that showed
        # only "keep rising" taught the policy to carry the cube out of reach and drop it. P-only
        # servo: with the integral term the loaded arm oscillated by ~5 cm about the hold point.
        if self.stage == 4:
            self.hold_at = eef + [0, 0, self.HOLD]
            self.next_stage()
        return servo(eef, quat, self.hold_at, self.grasp_rot, GRIPPER_CLOSED)
