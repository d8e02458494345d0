"""Square (and the round nut of its OoD variant): grasp the nut by its handle, align it over the
peg with its yaw at a multiple of 90 deg, lower, release above the peg, move away.

Up to the lift (stages 1-4), a stage whose exit condition holds hands over at once: the step
that meets it already gets the next stage's action. Returning the old stage's action there labels
one state (fingers open at the handle) "keep descending, open" in one demo step and "close" in
the next; a policy cloned from such demos parked at the handle with open fingers (measured: 8 of
12 traced failures never lifted the nut). From the carry on (stages 5-7) the old stage still acts
on its exit step: handing over there too releases the nut up to 5 mm higher, where it catches on
the peg's top (measured: the expert fell from 9/12 to 6/12 on the first seeds).
"""

from __future__ import annotations

import numpy as np

from fgbench.experts import EXPERTS
from fgbench.experts.base import (GRIPPER_CLOSED, GRIPPER_OPEN, T, Expert, carry_target, rot_z,
                                  top_down_grasp, wrap_to, yaw_of)


@EXPERTS.register("square")
class NutAssemblyExpert(Expert):
    CARRY_Z = 1.05  # eef height while carrying
    RELEASE_Z = 0.99  # eef height at release: the nut then slides down the peg (measured)

    def act(self, obs):
        env = self.env
        nut = env.nuts[env.nut_id]
        name = nut.name
        sim = env.sim
        eef, quat = obs["robot0_eef_pos"], obs["robot0_eef_quat_site"]
        nut_pos, nut_quat = obs[f"{name}_pos"], obs[f"{name}_quat"]
        handle = sim.data.site_xpos[sim.model.site_name2id(nut.important_sites["handle"])].copy()
        peg = sim.data.body_xpos[env.peg1_body_id if env.nut_id == 0 else env.peg2_body_id].copy()
        nut_rot = T.quat2mat(nut_quat)
        if self.stage == 0:  # fingers across the handle bar (which runs along the nut's x axis)
            self.grasp_rot = top_down_grasp(yaw_of(nut_quat), np.pi)
            self.next_stage()
        if self.stage == 1:  # hover above the handle
            target = handle + [0, 0, 0.06]
            if np.linalg.norm(target - eef) < 0.01 or self.stage_steps > 60:
                self.next_stage()
            else:
                return self.move(eef, quat, target, self.grasp_rot, GRIPPER_OPEN)
        if self.stage == 2:  # descend onto it
            target = handle + [0, 0, 0.0]
            if abs(target[2] - eef[2]) < 0.006 or self.stage_steps > 40:
                self.next_stage()
            else:
                return self.move(eef, quat, target, self.grasp_rot, GRIPPER_OPEN)
        if self.stage == 3:  # close
            if self.stage_steps >= 10:
                self.next_stage()
            else:
                return self.move(eef, quat, eef, self.grasp_rot, GRIPPER_CLOSED)
        if self.stage == 4:  # lift
            target = np.array([eef[0], eef[1], self.CARRY_Z])
            if abs(eef[2] - self.CARRY_Z) < 0.02 or self.stage_steps > 40:
                self.next_stage()
            else:
                return self.move(eef, quat, target, T.quat2mat(quat), GRIPPER_CLOSED)
        # square peg/nut: yaw to the nearest multiple of 90 deg (the round nut does not care)
        yaw = yaw_of(nut_quat)
        nut_rot_target = rot_z(yaw - wrap_to(yaw, np.pi / 2)) @ rot_z(-yaw) @ nut_rot
        eef_rot = T.quat2mat(quat)
        if self.stage == 5:  # carry the nut centre over the peg, aligned
            pos, rot = carry_target(eef, eef_rot, nut_pos, nut_rot, [peg[0], peg[1], nut_pos[2]], nut_rot_target)
            pos[2] = self.CARRY_Z
            aligned = np.linalg.norm(nut_pos[:2] - peg[:2]) < 0.004 and abs(wrap_to(yaw, np.pi / 2)) < 0.04
            if aligned or self.stage_steps > 120:
                self.next_stage()
            return self.move(eef, quat, pos, rot, GRIPPER_CLOSED)
        if self.stage == 6:  # lower, keeping the centre on the peg axis
            pos, rot = carry_target(eef, eef_rot, nut_pos, nut_rot, [peg[0], peg[1], nut_pos[2]], nut_rot_target)
            pos[2] = self.RELEASE_Z
            if abs(eef[2] - self.RELEASE_Z) < 0.005 or self.stage_steps > 60:
                self.next_stage()
            return self.move(eef, quat, pos, rot, GRIPPER_CLOSED, pos_gain=6.0)
        if self.stage == 7:  # release
            if self.stage_steps >= 8:
                self.next_stage()
            return self.move(eef, quat, eef, eef_rot, GRIPPER_OPEN)
        # back away up and off the nut: success needs the gripper clear of it
        return self.move(eef, quat, eef + [0, 0, 0.05], eef_rot, GRIPPER_OPEN)
