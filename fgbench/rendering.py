"""How fgbench renders camera observations (EnvConfig.fast_render, on by default).

On this project's machines frames come from Mesa's software renderer, where a frame costs what its
triangles and samples cost (docs/experiments.md, "Where a frame's time goes"). fgbench's settings:

- shadows and reflections off;
- no multisample anti-aliasing (robosuite's scene asks MuJoCo for 4 samples per pixel);
- view-frustum culling: mesh geoms whose bounding sphere lies wholly outside the camera's view are
  not drawn. They would produce no fragment, so the frame is the same pixel for pixel (tested); with
  shadows or reflections on, a geom outside the view could still show, so culling is off then.

Demonstrations and rollouts are rendered with the same settings, so a policy never sees another
renderer; `RENDER_REVISION` names the settings in every cache key of an artifact that holds frames.
"""

from __future__ import annotations

import mujoco
import numpy as np

# Bumped when rendered frames change, so cached artifacts that hold frames are made anew.
# 2: render contexts freed and bound explicitly (variant_env_class, bind_render_context); frames
#    made before could be uninitialised memory.
# 3: no multisample anti-aliasing (edges are no longer blended), and view-frustum culling (which
#    changes no pixel).
RENDER_REVISION = 3

# MuJoCo's samples per pixel of the offscreen buffer (robosuite's scene leaves MuJoCo's default 4).
OFFSCREEN_SAMPLES = 0
# Added to every bounding sphere: the scene's positions are float32.
_CULL_MARGIN = (1.01, 1e-3)  # (factor, metres)


def bind_render_context(sim) -> None:
    """Make `sim`'s offscreen render context the thread's current GL context (no-op without one).
    robosuite renders into whichever context is current and binds its own only when creating it,
    so two rendering envs in one process (or one freed beside another) would mix them up."""
    ctx = getattr(sim, "_render_context_offscreen", None)
    if ctx is not None:
        ctx.gl_ctx.make_current()


def set_offscreen_samples(task_model, samples: int = OFFSCREEN_SAMPLES) -> None:
    """Ask MuJoCo for `samples` per pixel in the model robosuite compiles next (its XML's
    <visual><quality offsamples>), so the render context is created with them."""
    from xml.etree import ElementTree

    visual = task_model.root.find("visual")
    if visual is None:
        visual = ElementTree.SubElement(task_model.root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ElementTree.SubElement(visual, "quality")
    quality.set("offsamples", str(int(samples)))


def use_fast_rendering(ctx, cull: bool = True) -> None:
    """Turn `ctx` (robosuite's offscreen render context) to fgbench's settings: shadows and
    reflections off and, with `cull`, view-frustum culling of mesh geoms."""
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    if cull and getattr(ctx, "fgbench_culler", None) is None:
        ctx.__class__ = _culling_class(type(ctx))
        ctx.fgbench_culler = FrustumCuller(ctx.model._model)


class FrustumCuller:
    """Which of a model's mesh geoms a camera cannot see: their bounding sphere (about the geom's
    frame, the largest distance of a vertex from it) lies wholly outside the view frustum."""

    def __init__(self, model):
        self.geoms = np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_MESH)
        radii = np.zeros(model.nmesh)
        for mesh in range(model.nmesh):
            start = model.mesh_vertadr[mesh]
            verts = model.mesh_vert[start:start + model.mesh_vertnum[mesh]]
            radii[mesh] = np.sqrt((verts.astype(np.float64) ** 2).sum(axis=1).max()) if len(verts) else 0.0
        factor, metres = _CULL_MARGIN
        self.radii = radii[model.geom_dataid[self.geoms]] * factor + metres
        self.outside = np.zeros(model.ngeom, dtype=bool)

    def outside_view(self, scn, data, width: int, height: int) -> np.ndarray:
        """A boolean per model geom: True for a mesh geom wholly outside the view of `scn`'s
        camera (as mjv_updateScene set it) for a `width` x `height` viewport."""
        left, right = scn.camera[0], scn.camera[1]  # the two eyes; a mono frame is their average
        eye = (np.asarray(left.pos, dtype=np.float64) + np.asarray(right.pos, dtype=np.float64)) / 2
        forward = np.asarray(left.forward, dtype=np.float64)
        up = np.asarray(left.up, dtype=np.float64)
        side = np.array([forward[1] * up[2] - forward[2] * up[1], forward[2] * up[0] - forward[0] * up[2],
                         forward[0] * up[1] - forward[1] * up[0]])  # forward x up (np.cross costs 0.2 ms)
        near, far = float(left.frustum_near), float(left.frustum_far)
        top, bottom = float(left.frustum_top), float(left.frustum_bottom)
        # mjr_render's half width: the camera's own, else the viewport's aspect ratio
        half_width = float(left.frustum_width) or 0.5 * width / height * (top - bottom)
        reach = abs(float(left.frustum_center)) + half_width  # both sides as wide as the wider one
        # camera coordinates (side, up, depth) of every mesh geom's centre
        rel = data.geom_xpos[self.geoms] - eye
        x, y, z = rel @ side, rel @ up, rel @ forward
        r = self.radii
        out = (z + r < near) | (z - r > far)
        if left.orthographic:
            out |= (np.abs(x) - r > reach) | (y - r > top) | (-y - r > -bottom)
        else:
            # the four side planes through the eye, as unit normals: a sphere is outside a plane
            # when its centre lies more than its radius on the outer side
            k = reach / near
            out |= (np.abs(x) - k * z) / np.hypot(1.0, k) > r
            out |= (y - top / near * z) / np.hypot(1.0, top / near) > r
            out |= (-y + bottom / near * z) / np.hypot(1.0, bottom / near) > r
        self.outside[:] = False
        self.outside[self.geoms] = out
        return self.outside


_CULLING_CLASSES: dict = {}


def _culling_class(base):
    """robosuite's offscreen render context `base` with frustum culling between the scene update
    and the draw (one subclass per base class)."""
    if base not in _CULLING_CLASSES:

        def render(self, width, height, camera_id=None, segmentation=False):
            flags = self.scn.flags
            if segmentation or flags[mujoco.mjtRndFlag.mjRND_SHADOW] or flags[mujoco.mjtRndFlag.mjRND_REFLECTION]:
                return base.render(self, width, height, camera_id=camera_id, segmentation=segmentation)
            if width > self.con.offWidth or height > self.con.offHeight:
                self.update_offscreen_size(max(width, self.model.vis.global_.offwidth),
                                           max(height, self.model.vis.global_.offheight))
            if camera_id is not None:
                self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE if camera_id == -1 else mujoco.mjtCamera.mjCAMERA_FIXED
                self.cam.fixedcamid = camera_id
            model, data = self.model._model, self.data._data
            mujoco.mjv_updateScene(model, data, self.vopt, self.pert, self.cam, mujoco.mjtCatBit.mjCAT_ALL, self.scn)
            outside = self.fgbench_culler.outside_view(self.scn, data, width, height)
            geoms = self.scn.geoms
            for i in range(self.scn.ngeom):
                geom = geoms[i]
                # a mesh geom without mesh data is skipped by the draw, its material state kept
                if (geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.objtype == mujoco.mjtObj.mjOBJ_GEOM
                        and outside[geom.objid]):
                    geom.dataid = -1
            mujoco.mjr_render(mujoco.MjrRect(0, 0, width, height), self.scn, self.con)

        _CULLING_CLASSES[base] = type(f"Culling{base.__name__}", (base,), {"render": render})
    return _CULLING_CLASSES[base]
