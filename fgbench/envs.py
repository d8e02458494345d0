"""Robosuite environments for (task, variant, modality), with seeded resets.

`make_env` builds the robosuite environment a task file names, with the variant's changes applied
through a subclass of that environment (`_load_model` runs on every hard reset, so the changes hold
on every episode), and wraps it in `TaskEnv`, which returns the modality's observations under
robomimic's key names and makes every reset a pure function of its seed.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import fgbench  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
import numpy as np

from fgbench import rendering
from fgbench.errors import FgbenchError, SpecError
from fgbench.rendering import bind_render_context, set_offscreen_samples, use_fast_rendering
from fgbench.sim import SIM_PATHS, default_sim
from fgbench.taskspec import MaterialChange, PlacementChange, TaskSpec, VariantSpec, get_task

CONTROL_FREQ = 20  # Hz, as robomimic collected its data
_fallbacks_told: set = set()  # (env name, reason) already said in this process


def import_robosuite():
    """Import robosuite quietly, once, with images in the usual top-row-first order."""
    # robosuite warns on import (no private macro file, optional robot packages) and on every make
    # (controller configs for body parts a Panda lacks): noise, not news. Errors still show.
    logging.getLogger("robosuite_logs").addFilter(lambda record: record.levelno >= logging.ERROR)
    import robosuite
    from robosuite import macros

    # MuJoCo renders bottom-up ("opengl"); "opencv" makes robosuite flip frames the right way up.
    macros.IMAGE_CONVENTION = "opencv"
    return robosuite


def robomimic_to_robosuite_key(key: str) -> str:
    return "object-state" if key == "object" else key


def _iter_samplers(sampler):
    """A robosuite placement sampler and, for composite samplers, every sampler inside it."""
    yield sampler
    for child in getattr(sampler, "samplers", {}).values():
        yield from _iter_samplers(child)


def apply_placement(root_sampler, change: PlacementChange) -> list[str]:
    """Set new ranges on every sampler whose name matches the change's glob; returns their names."""
    matched = [s for s in _iter_samplers(root_sampler) if fnmatch.fnmatchcase(s.name, change.sampler)]
    if not matched:
        names = [s.name for s in _iter_samplers(root_sampler)]
        raise SpecError(f"placement change names sampler {change.sampler!r}, but this environment has only {names}")
    for s in matched:
        if change.x_range is not None:
            s.x_range = list(change.x_range)
        if change.y_range is not None:
            s.y_range = list(change.y_range)
        if change.rotation is not None:
            s.rotation = list(change.rotation)
    return [s.name for s in matched]


def apply_material(model, change: MaterialChange) -> None:
    """Edit a material (and the file of its texture) in a robosuite model's MJCF asset tree."""
    robosuite = import_robosuite()
    asset = model.asset
    mat = next((m for m in asset.iter("material") if m.get("name") == change.material), None)
    if mat is None:
        names = sorted(m.get("name") for m in asset.iter("material") if m.get("name"))
        raise SpecError(f"material {change.material!r} not in this environment; its materials: {names}")
    if change.specular is not None:
        mat.set("specular", f"{change.specular:g}")
    if change.shininess is not None:
        mat.set("shininess", f"{change.shininess:g}")
    if change.texture is not None:
        textures = Path(robosuite.__file__).parent / "models" / "assets" / "textures"
        path = textures / change.texture
        if not path.is_file():
            raise SpecError(f"texture file {change.texture!r} not found in {textures}")
        tex = next((t for t in asset.iter("texture") if t.get("name") == mat.get("texture")), None)
        if tex is None:
            raise SpecError(f"material {change.material!r} has no texture to replace")
        tex.set("file", str(path))


_VARIANT_CLASSES: dict[tuple, type] = {}


def _random_states(env) -> tuple:
    """The states of the generators robosuite draws from: the env's rng and numpy's global one."""
    _, keys, pos, *_ = np.random.get_state()
    return repr(env.rng.bit_generator.state), keys.tobytes(), pos


def variant_env_class(env_name: str, variant: VariantSpec, fast_render: bool):
    """A subclass of robosuite's `env_name` that applies `variant` whenever the model is (re)built.

    robosuite registers every environment subclass by class name, so the name is made unique, and
    classes are reused for equal variants.
    """
    key = (env_name, repr(variant), fast_render)
    if key in _VARIANT_CLASSES:
        return _VARIANT_CLASSES[key]
    robosuite = import_robosuite()
    from robosuite.environments.base import REGISTERED_ENVS

    if env_name not in REGISTERED_ENVS:
        raise SpecError(f"robosuite has no environment {env_name!r}")
    base = REGISTERED_ENVS[env_name]

    def _load_model(self):
        # Whether building the model draws random numbers (lift's cube size comes from self.rng):
        # then each seed has its own model and only a hard reset, which rebuilds it, reproduces it.
        before = _random_states(self)
        base._load_model(self)
        self.fgbench_model_is_random = _random_states(self) != before
        for change in variant.materials:
            apply_material(self.model, change)
        for change in variant.placements:
            apply_placement(self.placement_initializer, change)
        if fast_render and self.has_offscreen_renderer:
            set_offscreen_samples(self.model)

    def _reset_internal(self):
        # Samplers keep the rng they were built with; point them all at the env's current one so a
        # reset seeded through `self.rng` fixes object placement too, after a soft reset as well.
        for sampler in _iter_samplers(self.placement_initializer):
            sampler.rng = self.rng
        base._reset_internal(self)  # robosuite creates the offscreen render context here, not earlier
        ctx = getattr(self.sim, "_render_context_offscreen", None)
        if fast_render and ctx is not None:
            use_fast_rendering(ctx)

    def _initialize_sim(self, xml_string=None):
        # A hard reset replaces the sim here. robosuite frees the old one only with its on-screen
        # renderer; otherwise the old sim and its render context are left to the garbage collector,
        # which may free them while the new context is current, and freeing a render context
        # deletes the GL framebuffers of whichever context is current: every later frame of that
        # episode is then uninitialised memory (docs/experiments.md). Free it now, in its own context.
        old = getattr(self, "sim", None)
        if old is not None and getattr(old, "_render_context_offscreen", None) is not None:
            bind_render_context(old)
            self._destroy_sim()
        base._initialize_sim(self, xml_string)

    cls_name = f"Fgbench_{env_name}_{variant.name}_{len(_VARIANT_CLASSES)}"
    cls = type(cls_name, (base,), {"_load_model": _load_model, "_initialize_sim": _initialize_sim,
                                   "_reset_internal": _reset_internal})
    _VARIANT_CLASSES[key] = cls
    return cls


@dataclass(frozen=True)
class EnvConfig:
    task: str
    variant: str = "in_domain"
    modality: str = "low_dim"
    record_frames: bool = False  # also render `frame_camera` (for image-based detectors)
    fast_render: bool = True
    sim: str = field(default_factory=default_sim)  # "fast" or "reference" (SIM_PATHS)


class _SuccessRecorder:
    """An environment's `_check_success`, remembering its last answer. Every task's reward() checks
    success after the step's physics; checking again for TaskEnv.step's success cost a quarter of a
    tool_hang control step (its check tests contacts)."""

    def __init__(self, check):
        self.check = check
        self.last: bool | None = None

    def __call__(self):
        self.last = self.check()
        return self.last


class TaskEnv:
    """One robosuite environment of a (task, variant, modality), seeded per reset."""

    def __init__(self, config: EnvConfig):
        self.config = config
        self.spec: TaskSpec = get_task(config.task)
        self.variant: VariantSpec = self.spec.variant(config.variant)
        self.modality = self.spec.modality(config.modality)
        self.cameras, self.image_size = _cameras(config)
        self.env_name = self.variant.env_name or self.spec.env_name
        self.env_kwargs = {**self.spec.env_kwargs, **self.variant.env_kwargs}

        robosuite = import_robosuite()
        from robosuite.controllers import load_composite_controller_config

        cls = variant_env_class(self.env_name, self.variant, config.fast_render)
        render = bool(self.cameras)
        try:
            self.env = cls(
                robots=list(self.spec.robots),
                controller_configs=load_composite_controller_config(controller="BASIC"),
                has_renderer=False,
                has_offscreen_renderer=render,
                use_camera_obs=render,
                camera_names=list(self.cameras) or "agentview",
                camera_heights=self.image_size,
                camera_widths=self.image_size,
                control_freq=CONTROL_FREQ,
                horizon=self.spec.horizon,
                ignore_done=True,  # the rollout loop owns the horizon
                reward_shaping=False,
                hard_reset=True,
                **self.env_kwargs,
            )
        except Exception as exc:
            if render and ("EGL" in str(exc) or "OSMesa" in str(exc) or "GL" in type(exc).__name__):
                raise FgbenchError(
                    f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {exc}; "
                    "run scripts/setup.sh (installs libegl1/libosmesa6) or try MUJOCO_GL=osmesa"
                ) from exc
            raise
        self._robosuite_version = robosuite.__version__
        self._success = _SuccessRecorder(self.env._check_success)
        self.env._check_success = self._success  # reward() asks it after each step; step() reuses the answer
        self.action_dim = int(self.env.action_dim)
        self._fast = self._fast_step(config.sim)
        self.seed: int | None = None
        self._last_obs: dict | None = None
        self.soft_resets = True  # where exact (reset_reason); False: every reset hard, as robosuite's own

    def _fast_step(self, sim: str):
        """The compiled control step if `sim` asks for it and this environment allows it; None
        means robosuite's own env.step (with a one-line notice, once, when "fast" was asked for)."""
        from fgbench.fastcontrol import FastStep, unsupported_reason

        if sim not in SIM_PATHS:
            raise FgbenchError(f"sim {sim!r} unknown; choose from {', '.join(SIM_PATHS)}")
        if sim == "reference":
            return None
        reason = unsupported_reason(self.env)
        if reason is None:
            return FastStep(self.env)
        if (self.env_name, reason) not in _fallbacks_told:
            _fallbacks_told.add((self.env_name, reason))
            from fgbench.cache import notice

            notice(f"{self.config.task}: the fast control step does not support this environment ({reason}); "
                   "it runs robosuite's own env.step")
        return None

    @property
    def gripper_dims(self) -> tuple[int, ...]:
        """The action dims that command grippers (robosuite's split of each robot's action, robots
        in order): what a detector comparing arm motions leaves out."""
        dims, start = [], 0
        for robot in self.env.robots:
            cc = robot.composite_controller
            for part in cc.grippers:
                begin, end = cc._action_split_indexes[part]
                dims += range(start + begin, start + end)
            start += robot.action_dim
        return tuple(dims)

    @property
    def sim_path(self) -> str:
        """The control-step path this environment takes: "fast" or "reference"."""
        return "reference" if self._fast is None else "fast"

    # -- episode control -------------------------------------------------------------------------
    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Start an episode whose initial state depends only on `seed` (robot noise, object placement).

        A soft reset (the same model, its state reset and drawn anew) where it gives exactly the
        state a hard one would (tests/test_envs.py): when building the model draws no random
        numbers. Otherwise robosuite's hard reset, which rebuilds the model (`reset_reason`)."""
        self.seed = int(seed)
        self.env.rng = np.random.default_rng(self.seed)
        self.env.hard_reset = self.reset_reason is not None
        try:
            raw = self.env.reset()
        finally:
            self.env.hard_reset = True
        return self._observe(raw)

    @property
    def reset_reason(self) -> str | None:
        """Why this environment's resets are hard (None: they are soft, and exact)."""
        if not self.soft_resets:
            return "soft resets are turned off for this environment"
        if getattr(self.env, "fgbench_model_is_random", True):
            return (f"building {self.env_name}'s model draws random numbers (e.g. an object's size), so each "
                    "seed has its own model and only a hard reset rebuilds it")
        return None

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool]:
        """Apply one action; returns (observation, reward, success)."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise FgbenchError(f"action has shape {action.shape}; {self.config.task} takes ({self.action_dim},)")
        bind_render_context(self.env.sim)
        self._success.last = None
        raw, reward, _, _ = (self._fast.step if self._fast is not None else self.env.step)(action)
        success = self._success.last if self._success.last is not None else self.is_success()
        return self._observe(raw), float(reward), bool(success)

    def displace(self, disturbance) -> dict[str, np.ndarray]:
        """Apply a "displace" disturbance now: move the object on its free joint by its offset, stop
        it, and return fresh observations (without the refresh the policy would act on the pre-jump
        pose for one step)."""
        data = self.env.sim.data
        qpos = data.get_joint_qpos(disturbance.joint).copy()
        qpos[:3] += np.asarray(disturbance.offset)
        data.set_joint_qpos(disturbance.joint, qpos)
        data.set_joint_qvel(disturbance.joint, np.zeros(6))
        return self.refresh()

    def refresh(self) -> dict[str, np.ndarray]:
        """Observations of the current sim state (after the state was changed from outside)."""
        bind_render_context(self.env.sim)
        self.env.sim.forward()
        return self._observe(self.env._get_observations(force_update=True))

    def is_success(self) -> bool:
        return bool(self.env._check_success())

    # -- observations ----------------------------------------------------------------------------
    def _observe(self, raw: dict) -> dict[str, np.ndarray]:
        obs = {key: np.asarray(raw[robomimic_to_robosuite_key(key)]) for key in self.modality.obs_keys}
        for cam in self.cameras:
            obs[f"{cam}_image"] = raw[f"{cam}_image"]
        self._last_obs = obs
        self._raw_obs = raw
        return obs

    @property
    def raw_obs(self) -> dict:
        """Every observation robosuite produced at the last step, privileged state included (for experts)."""
        return self._raw_obs

    def frame(self) -> np.ndarray | None:
        """The detector camera's latest frame (H, W, 3 uint8), or None if frames are not recorded."""
        key = f"{self.spec.frame_camera}_image"
        return None if self._last_obs is None or key not in self._last_obs else self._last_obs[key]

    def get_state(self) -> np.ndarray:
        """Flattened MuJoCo state, as robomimic stores it under `states`."""
        return np.asarray(self.env.sim.get_state().flatten())

    def env_args(self) -> dict:
        return env_args(self.config)

    def env_args_json(self) -> str:
        return json.dumps(self.env_args(), sort_keys=True)

    def close(self) -> None:
        if self.env.sim is not None:
            bind_render_context(self.env.sim)  # its GL objects are freed in its own context
        self.env.close()

    def __enter__(self) -> "TaskEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def render_key(config: EnvConfig) -> tuple:
    """What a cached artifact made in envs of `config` adds to its key for its frames: the render
    revision if they render, nothing otherwise (so low-dim demos keep their keys)."""
    return ({"render_revision": rendering.RENDER_REVISION},) if _cameras(config)[0] else ()


def _cameras(config: EnvConfig) -> tuple[tuple[str, ...], int]:
    """The cameras a TaskEnv of `config` renders, and their image size."""
    spec = get_task(config.task)
    modality = spec.modality(config.modality)
    cameras = list(modality.cameras)
    if config.record_frames and spec.frame_camera not in cameras:
        cameras.append(spec.frame_camera)
    return tuple(cameras), (modality.image_size if config.modality == "image" else 84)


def env_args(config: EnvConfig) -> dict:
    """robomimic's `data.attrs["env_args"]` of a TaskEnv of `config`, plus the fgbench
    task/variant that produced it; computed without building the environment (seconds saved per file)."""
    from importlib.metadata import version

    spec = get_task(config.task)
    variant = spec.variant(config.variant)
    cameras, image_size = _cameras(config)
    return {
        "env_name": variant.env_name or spec.env_name,
        "env_version": version("robosuite"),
        "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
        "env_kwargs": {
            "robots": list(spec.robots),
            "control_freq": CONTROL_FREQ,
            "horizon": spec.horizon,
            "reward_shaping": False,
            "camera_names": list(cameras),
            "camera_heights": image_size,
            "camera_widths": image_size,
            "controller": "BASIC",
            **spec.env_kwargs, **variant.env_kwargs,
        },
        "fgbench": {
            "task": config.task,
            "variant": config.variant,
            "modality": config.modality,
            "fast_render": config.fast_render,
            "sim": config.sim,
        },
    }


def make_env(task: str, variant: str = "in_domain", modality: str = "low_dim", **kwargs) -> TaskEnv:
    return TaskEnv(EnvConfig(task=task, variant=variant, modality=modality, **kwargs))
