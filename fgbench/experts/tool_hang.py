"""ToolHang: insert the hook frame into the stand, then hang the wrench's ring on the frame's hook bar.

Stages:
  0-3   frame: fingers across its rod at the grip; hover, descend, close.
  4-6   lift and turn it upright (tip down, hook bar pointing +x), tip over the stand's hole, lower it in.
  7-9   open, back out along the approach axis, rise to the travel height.
  10-13 wrench: hover over its grip (fingers across the handle), descend, close, lift.
  14-19 ring path (RING_PATH), in the hook's own coordinates: hover flat over the bar's end post, lower
        the hole around the post, tilt 37.5 deg (outward side down) pivoting on the ring centre, drop
        to the bar, swing to 60 deg while moving inboard of the post, slide in along the bar.
  20-21 open, back out along the approach axis.

Sliding the ring straight onto the bar cannot work: bar + end post are 19.5 mm tall, the octagonal
hole's inscribed diameter 19.4 mm. The tilted path was planned in 2-D (the bar's vertical plane).
"""

from __future__ import annotations

import numpy as np

from fgbench.experts import EXPERTS
from fgbench.experts.base import (GRIPPER_CLOSED, GRIPPER_OPEN, T, Expert, carry_target, rot_z,
                                  rotation_error, servo, top_down_grasp, yaw_of)


@EXPERTS.register("tool_hang")
class ToolHangExpert(Expert):
    HOOK_YAW = 0.0  # hook bar pointing +x (away from the robot): the frame's insertion pose is comfortable
    TRAVEL_Z = 1.22  # eef height between the frame and the wrench: lower knocks the inserted frame over
    FRAME_LIFT_Z = 1.15  # eef height while turning the frame upright: its tip hangs ~15 cm below the grip
    TIP_HOVER = 0.03  # tip height above the stand's top before the descent
    TIP_TOL = 0.0025  # m: tip-over-hole tolerance (hole 10 mm wide, tip 6.5 mm, rod 7.5 mm square)
    # Ring centre path in the hook's coordinates: (m outward from the bar's end, m up from its axis, tilt in
    # deg, ramp steps, timeout steps, tolerance m). Planned in 2-D with the octagon's 9.7 mm inscribed
    # radius: the hole keeps the end post inside while tilting to 37.5 deg (where the post's window is
    # -5.6..-1.9 mm), drops below the post there, then swings on. Clearance along it is ~1.5 mm.
    RING_PATH = [
        (-0.00375, 0.030, 0.0, 0, 120, 0.003),  # hover over the post
        (-0.00375, 0.010, 0.0, 15, 50, 0.001),  # hole around the post, 2.75 mm above the bar
        (-0.00375, 0.010, 37.5, 30, 60, 0.001),  # tilt, outward side down
        (-0.00375, 0.003, 37.5, 15, 40, 0.0015),  # drop: the hole now passes the bar's end below the post
        (-0.0075, 0.001, 60.0, 30, 60, 0.0015),  # swing on, moving inboard of the post (past ~65 deg the wrist
        # cannot follow: the hand would point back at the robot)
        (-0.02, 0.0, 60.0, 15, 40, 0.004),  # slide in along the bar: 5 % of its length is the minimum
    ]

    INTEGRAL_GAIN = 0.3  # per metre-step; base's 1.5 winds up past its zone and then freezes off target
    INTEGRAL_MAX = 0.01  # m: cap on the integral's offset

    def move(self, eef_pos, eef_quat, target_pos, target_rot, gripper, *, arm="right", **kwargs):
        """base.move with anti-windup: the integral resets outside its zone and its offset is capped."""
        error = np.asarray(target_pos) - eef_pos
        acc = self._integral.setdefault(arm, np.zeros(3))
        if np.linalg.norm(error) < self.INTEGRAL_ZONE:
            acc += error
        else:
            acc[:] = 0.0
        offset = np.clip(self.INTEGRAL_GAIN * acc, -self.INTEGRAL_MAX, self.INTEGRAL_MAX)
        acc[:] = offset / self.INTEGRAL_GAIN
        return servo(eef_pos, eef_quat, np.asarray(target_pos) + offset, target_rot, gripper, **kwargs)

    def next_stage(self) -> None:
        super().next_stage()
        self._entered = True

    # ---------------------------------------------------------------- state
    def _site(self, name):
        sim = self.env.sim
        i = sim.model.site_name2id(name)
        return sim.data.site_xpos[i].copy(), sim.data.site_xmat[i].reshape(3, 3).copy()

    def _body(self, name):
        sim = self.env.sim
        i = sim.model.body_name2id(name)
        return sim.data.body_xpos[i].copy(), sim.data.body_xmat[i].reshape(3, 3).copy()

    def _geom(self, name):
        sim = self.env.sim
        i = sim.model.geom_name2id(name)
        return sim.data.geom_xpos[i].copy(), sim.data.geom_xmat[i].reshape(3, 3).copy()

    def _hole(self):
        """The stand's hole: centre of its four walls (not stand_mount_site), at the stand's top."""
        walls = np.mean([self._geom(f"stand_wall{i}")[0] for i in range(4)], axis=0)
        top, _ = self._site("stand_mount_site")
        return np.array([walls[0], walls[1], top[2]])

    # ---------------------------------------------------------------- stages
    def act(self, obs):
        if getattr(self, "_entered", False):
            # base.move() integrates the step that called next_stage() into the new stage: drop it
            self._integral.clear()
            self._entered = False
        eef, quat = obs["robot0_eef_pos"], obs["robot0_eef_quat_site"]
        eef_rot = T.quat2mat(quat)
        s = self.stage

        # ---------------- frame
        grip, _ = self._geom("frame_grip_frame")
        _, frame_rot = self._body("frame_root")
        if s == 0:  # fingers across the rod: eef y along the rod (frame z), turning the wrist least
            rod = frame_rot[:, 2]
            self.grasp_rot = top_down_grasp(np.arctan2(rod[1], rod[0]), np.pi)
            self.next_stage()
            s = self.stage
        if s == 1:
            target = grip + [0, 0, 0.08]
            if np.linalg.norm(target - eef) < 0.01 or self.stage_steps > 60:
                self.next_stage()
            return self.move(eef, quat, target, self.grasp_rot, GRIPPER_OPEN)
        if s == 2:
            target = grip
            if np.linalg.norm(target - eef) < 0.004 or self.stage_steps > 40:
                self.next_stage()
            return self.move(eef, quat, target, self.grasp_rot, GRIPPER_OPEN)
        if s == 3:
            if self.stage_steps >= 10:
                self.next_stage()
            return self.move(eef, quat, grip, self.grasp_rot, GRIPPER_CLOSED)
        hole = self._hole()
        tip, _ = self._site("frame_tip_site")
        # upright: frame z up (tip down), frame -x (corner -> hang site) along the hook's direction
        frame_up = rot_z(self.HOOK_YAW + np.pi)
        if s == 4:  # lift and turn upright, the grip heading over the stand
            pos, rot = carry_target(eef, eef_rot, tip, frame_rot, hole + [0, 0, self.TIP_HOVER + 0.05], frame_up)
            pos[2] = max(pos[2], min(eef[2] + 0.03, self.FRAME_LIFT_Z))
            err = np.linalg.norm(rotation_error(frame_up, frame_rot))
            if (err < 0.05 and np.linalg.norm(tip[:2] - hole[:2]) < 0.01) or self.stage_steps > 120:
                self.next_stage()
            return self.move(eef, quat, pos, rot, GRIPPER_CLOSED, max_rot=0.4)
        if s == 5:  # tip just above the hole
            pos, rot = carry_target(eef, eef_rot, tip, frame_rot, hole + [0, 0, self.TIP_HOVER], frame_up)
            if np.linalg.norm(tip[:2] - hole[:2]) < self.TIP_TOL or self.stage_steps > 60:
                self.next_stage()
            return self.move(eef, quat, pos, rot, GRIPPER_CLOSED, max_rot=0.4)
        if s == 6:  # down into the hole
            base, _ = self._geom("stand_base")
            pos, rot = carry_target(eef, eef_rot, tip, frame_rot, [hole[0], hole[1], base[2] + 0.02], frame_up)
            if tip[2] < base[2] + 0.03 or self.stage_steps > 80:
                self.next_stage()
            return self.move(eef, quat, pos, rot, GRIPPER_CLOSED, pos_gain=5.0, max_rot=0.4)
        if s == 7:
            if self.stage_steps >= 10:
                self.release_pos, self.release_rot = eef.copy(), eef_rot.copy()
                self.next_stage()
            return self.move(eef, quat, eef, eef_rot, GRIPPER_OPEN)
        if s == 8:  # back out along the approach axis (eef z), slowly
            target = self.release_pos - 0.08 * self.release_rot[:, 2]
            if np.linalg.norm(target - eef) < 0.01 or self.stage_steps > 60:
                self.next_stage()
            return self.move(eef, quat, target, self.release_rot, GRIPPER_OPEN, pos_gain=4.0)
        if s == 9:  # up to the travel height
            target = np.array([eef[0], eef[1], self.TRAVEL_Z])
            if eef[2] > self.TRAVEL_Z - 0.04 or self.stage_steps > 50:
                self.next_stage()
            return self.move(eef, quat, target, self.release_rot, GRIPPER_OPEN, pos_gain=5.0)

        # ---------------- wrench
        tool_grip, _ = self._body("tool_grip_main")
        _, tool_rot = self._body("tool_root")
        ring, _ = self._site("tool_hole1_center")
        if s == 10:  # over the wrench's grip, fingers across the handle (tool y)
            self.grasp_rot = top_down_grasp(yaw_of(T.mat2quat(tool_rot)), np.pi)
            target = tool_grip + [0, 0, 0.06]
            # come down a funnel: 1 m higher per m still to go, capped at the travel height
            target[2] = min(self.TRAVEL_Z, target[2] + np.linalg.norm(tool_grip[:2] - eef[:2]))
            if np.linalg.norm(target - eef) < 0.01 or self.stage_steps > 100:
                self.next_stage()
            return self.move(eef, quat, target, self.grasp_rot, GRIPPER_OPEN, pos_gain=8.0)
        if s == 11:
            target = tool_grip.copy()
            if np.linalg.norm(target - eef) < 0.004 or self.stage_steps > 40:
                self.next_stage()
            return self.move(eef, quat, target, self.grasp_rot, GRIPPER_OPEN)
        if s == 12:
            if self.stage_steps >= 10:
                self.next_stage()
            return self.move(eef, quat, tool_grip, self.grasp_rot, GRIPPER_CLOSED)
        if s == 13:  # lift
            target = np.array([eef[0], eef[1], self.TRAVEL_Z - 0.1])
            if eef[2] > self.env.table_offset[2] + 0.17 or self.stage_steps > 40:  # then carry, rising further
                self.next_stage()
            return self.move(eef, quat, target, self.grasp_rot, GRIPPER_CLOSED, pos_gain=5.0)
        if 14 <= s < 14 + len(self.RING_PATH):
            # ring waypoints in the hook's coordinates, reached by linear ramps between them
            target = self.RING_PATH[s - 14]
            ramp, timeout, tol = target[3:]
            start = self.RING_PATH[s - 15] if s > 14 else target
            frac = min(1.0, self.stage_steps / ramp) if ramp else 1.0
            cur = [a + frac * (b - a) for a, b in zip(start[:3], target[:3])]
            point, rot_t = self._ring_goal(tool_rot, *cur)
            if s == 14:  # come in from above: 0.6 m higher per m still to go, up to 6 cm
                point[2] += min(0.06, 0.6 * np.linalg.norm(point[:2] - ring[:2]))
            pos, rot = carry_target(eef, eef_rot, ring, tool_rot, point, rot_t)
            err = np.linalg.norm(ring - point)
            if (frac >= 1.0 and err < tol and np.linalg.norm(rotation_error(rot_t, tool_rot)) < 0.03) \
                    or self.stage_steps > timeout:
                self.next_stage()
            return self.move(eef, quat, pos, rot, GRIPPER_CLOSED, max_rot=0.2)
        if s == 14 + len(self.RING_PATH):
            if self.stage_steps >= 10:
                self.release_pos, self.release_rot = eef.copy(), eef_rot.copy()
                self.next_stage()
            return self.move(eef, quat, eef, eef_rot, GRIPPER_OPEN)
        # back out along the approach axis, clear of the wrench
        return self.move(eef, quat, self.release_pos - 0.08 * self.release_rot[:, 2], self.release_rot, GRIPPER_OPEN,
                         pos_gain=4.0)

    def _ring_goal(self, tool_rot, out, up, tilt_deg):
        """World point and wrench orientation for the ring centre `out` m beyond the bar's end and `up` m
        above its axis, tilted `tilt_deg` about the horizontal normal to the bar (outward side down)."""
        hang, _ = self._site("frame_hang_site")
        corner, _ = self._site("frame_intersection_site")
        _, frame_rot = self._body("frame_root")
        z = frame_rot[:, 2]
        x = hang - corner
        x -= z * (x @ z)
        x /= np.linalg.norm(x)  # outward along the bar
        y = np.cross(z, x)  # tilt axis: +tilt turns the outward side down
        # flat wrench: ring axis = z, handle (tool x) along -y or +y, whichever it is nearer (less wrist
        # turn); then a flat of the octagonal hole faces the bar: the widest opening around its 7.5 mm width
        sign = -1.0 if tool_rot[:, 0] @ y < 0 else 1.0
        flat = np.column_stack([sign * y, -sign * x, z])
        turn = T.quat2mat(T.axisangle2quat(y * np.radians(tilt_deg)))
        return hang + out * x + up * z, turn @ flat
