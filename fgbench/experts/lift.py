"""Lift: grasp the cube top-down across two faces, raise it and hold it there."""

from __future__ import annotations

import numpy as np

from fgbench.experts import EXPERTS
from fgbench.experts.base import GRIPPER_CLOSED, GRIPPER_OPEN, Expert, servo, top_down_grasp, yaw_of


@EXPERTS.register("lift")
class LiftExpert(Expert):
    HOVER = 0.06  # m above the cube while the hand is still off to the side
    ALIGNED = 0.005  # m of horizontal error at which the hand descends all the way
    AIM_BELOW = 0.015  # m: the descent aims this far below the grasp height, so the hand arrives moving
    GRASP_Z = -0.005  # m from the cube's centre at which the fingers close
    HOLD = 0.10  # m the grasped cube is raised (success needs 0.04) and then held, still

    def act(self, obs):
        eef, quat, cube = obs["robot0_eef_pos"], obs["robot0_eef_quat_site"], obs["cube_pos"]
        if self.stage == 0:  # choose the grasp once: yaw of the cube modulo its 90 deg symmetry
            self.grasp_rot = top_down_grasp(yaw_of(obs["cube_quat"]), np.pi / 2)
            self.next_stage()
        if self.stage == 1:
            # Approach in one motion, descending as the hand comes over the cube. An earlier expert
            # stopped at a hover point and again at the grasp point (P-servo, integral term): BC
            # policies learnt those near-zero actions and stalled there without closing, the cause
            # of most of their in-domain failures (measured; tasks/lift.toml). This stage is a
            # function of the observation alone and never commands a standstill before the grasp.
            xy_error = np.linalg.norm(cube[:2] - eef[:2])
            height = np.clip((xy_error - self.ALIGNED) / 0.02, 0.0, 1.0) * self.HOVER
            at_grasp = eef[2] - cube[2] < self.GRASP_Z and xy_error < 0.01
            if at_grasp or self.stage_steps > 100:
                self.next_stage()
            target = cube + [0, 0, height + self.GRASP_Z - self.AIM_BELOW]
            return servo(eef, quat, target, self.grasp_rot, GRIPPER_OPEN)
        if self.stage == 2:  # close, and raise once the fingers have closed on the cube
            closing = obs["robot0_gripper_qpos"][0] < 0.03  # 0.04 open, ~0.021 on the cube
            if (self.stage_steps >= 8 and closing) or self.stage_steps > 30:
                self.next_stage()
            return servo(eef, quat, eef, self.grasp_rot, GRIPPER_CLOSED)
        # raise to a fixed height and hold: rollouts run to a fixed horizon, and demos that showed
        # only "keep rising" taught the policy to carry the cube out of reach and drop it. P-only
        # servo: with the integral term the loaded arm oscillated by ~5 cm about the hold point.
        if self.stage == 3:
            self.hold_at = eef + [0, 0, self.HOLD]
            self.next_stage()
        return servo(eef, quat, self.hold_at, self.grasp_rot, GRIPPER_CLOSED)
