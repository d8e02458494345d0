"""Task and variant specifications, read from the TOML files in `tasks/`.

A task file is data: the robosuite environment, its horizon, the observation keys of each
modality, and its variants. A variant is a list of changes that `fgbench.envs` knows how to apply:
another robosuite environment (`env_name`), extra constructor arguments (`env_kwargs`), object
placement ranges (`placements`) and object materials (`materials`). Adding a variant therefore
needs only a new `[variants.<name>]` table in a task file.

`ood_all` is built from every variant marked `table5 = true` (the paper's Table 5 changes) unless
the file defines it itself.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from fgbench.data import IN_DOMAIN
from fgbench.errors import SpecError, UnknownNameError
from fgbench.registry import Registry

MODALITIES = ("low_dim", "image")
OOD_ALL = "ood_all"


def _check_keys(where: str, table: dict, allowed: set[str], required: set[str] = frozenset()) -> None:
    unknown = set(table) - allowed
    if unknown:
        raise SpecError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    missing = set(required) - set(table)
    if missing:
        raise SpecError(f"{where}: missing required key(s) {sorted(missing)}")


def _range(where: str, value: Any) -> tuple[float, float]:
    if isinstance(value, (int, float)):
        return float(value), float(value)
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value)):
        raise SpecError(f"{where}: expected a number or [low, high], got {value!r}")
    low, high = float(value[0]), float(value[1])
    if low > high:
        raise SpecError(f"{where}: low {low} is above high {high}")
    return low, high


@dataclass(frozen=True)
class PlacementChange:
    """New sampling ranges for the robosuite placement sampler(s) whose name matches `sampler` (a glob)."""

    sampler: str
    x_range: tuple[float, float] | None = None
    y_range: tuple[float, float] | None = None
    rotation: tuple[float, float] | None = None  # radians; the file gives degrees (rotation_deg)

    @classmethod
    def parse(cls, where: str, table: dict) -> "PlacementChange":
        _check_keys(where, table, {"sampler", "x_range", "y_range", "rotation_deg"}, {"sampler"})
        rot = table.get("rotation_deg")
        return cls(
            sampler=str(table["sampler"]),
            x_range=_range(f"{where}.x_range", table["x_range"]) if "x_range" in table else None,
            y_range=_range(f"{where}.y_range", table["y_range"]) if "y_range" in table else None,
            rotation=tuple(math.radians(v) for v in _range(f"{where}.rotation_deg", rot)) if rot is not None else None,
        )


@dataclass(frozen=True)
class MaterialChange:
    """New attributes for a named MJCF material; `texture` swaps the file of the texture it uses."""

    material: str
    texture: str | None = None  # file name in robosuite/models/assets/textures, e.g. "blue-wood.png"
    specular: float | None = None
    shininess: float | None = None

    @classmethod
    def parse(cls, where: str, table: dict) -> "MaterialChange":
        _check_keys(where, table, {"material", "texture", "specular", "shininess"}, {"material"})
        for key in ("specular", "shininess"):
            if key in table and not 0.0 <= float(table[key]) <= 1.0:
                raise SpecError(f"{where}.{key}: must lie in [0, 1], got {table[key]}")
        return cls(
            material=str(table["material"]),
            texture=table.get("texture"),
            specular=float(table["specular"]) if "specular" in table else None,
            shininess=float(table["shininess"]) if "shininess" in table else None,
        )


@dataclass(frozen=True)
class VariantSpec:
    name: str
    description: str = ""
    table5: bool = False  # one of the paper's Table 5 changes (these make up ood_all)
    env_name: str | None = None
    env_kwargs: dict = field(default_factory=dict)
    placements: tuple[PlacementChange, ...] = ()
    materials: tuple[MaterialChange, ...] = ()
    notes: str = ""

    @property
    def is_ood(self) -> bool:
        return self.name != IN_DOMAIN

    @property
    def appearance_only(self) -> bool:
        """Changes only how things look (materials, textures): a low-dim policy's observations, and
        so its rollouts, are bit-identical to in-domain ones with the same seeds."""
        return bool(self.materials) and not (self.placements or self.env_name or self.env_kwargs)

    @property
    def dynamics(self) -> tuple:
        """Everything the variant changes except appearance. Two variants with equal `dynamics` give
        bit-identical low-dim rollouts for the same seeds (lift's ood_all and ood_position do)."""
        return (self.env_name, json.dumps(self.env_kwargs, sort_keys=True), self.placements)

    @classmethod
    def parse(cls, where: str, name: str, table: dict) -> "VariantSpec":
        allowed = {"description", "table5", "env_name", "env_kwargs", "placements", "materials", "notes", "compose"}
        _check_keys(where, table, allowed)
        return cls(
            name=name,
            description=str(table.get("description", "")),
            table5=bool(table.get("table5", False)),
            env_name=table.get("env_name"),
            env_kwargs=dict(table.get("env_kwargs", {})),
            placements=tuple(
                PlacementChange.parse(f"{where}.placements[{i}]", p) for i, p in enumerate(table.get("placements", []))
            ),
            materials=tuple(
                MaterialChange.parse(f"{where}.materials[{i}]", m) for i, m in enumerate(table.get("materials", []))
            ),
            notes=str(table.get("notes", "")),
        )

    @classmethod
    def compose(cls, where: str, name: str, parts: list["VariantSpec"], description: str) -> "VariantSpec":
        """All changes of `parts` at once. Two parts that set different env_name or the same env_kwarg clash."""
        env_names = {p.env_name for p in parts if p.env_name}
        if len(env_names) > 1:
            raise SpecError(f"{where}: variants {[p.name for p in parts]} set different env_name {sorted(env_names)}")
        kwargs: dict = {}
        for p in parts:
            clash = set(kwargs) & set(p.env_kwargs)
            if clash:
                raise SpecError(f"{where}: env_kwargs {sorted(clash)} set by more than one composed variant")
            kwargs.update(p.env_kwargs)
        return cls(
            name=name,
            description=description or "all of: " + ", ".join(p.name for p in parts),
            env_name=env_names.pop() if env_names else None,
            env_kwargs=kwargs,
            placements=tuple(c for p in parts for c in p.placements),
            materials=tuple(c for p in parts for c in p.materials),
            notes=" ".join(f"[{p.name}] {p.notes}" for p in parts if p.notes),
        )


@dataclass(frozen=True)
class DisturbanceSpec:
    """A seeded mid-episode disturbance, applied on top of a variant.

    kind "action_noise": Gaussian noise of std `sigma` added to the executed action on `dims`
        during steps [start, start + duration).
    kind "displace": at step `start`, the object on free joint `joint` jumps by `offset` (m) and
        stops (velocity zeroed); observations are refreshed before the policy acts again.
    """

    name: str
    kind: str
    start: int
    description: str = ""
    dims: tuple[int, ...] = ()
    sigma: float = 0.0
    duration: int = 0
    joint: str = ""
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def parse(cls, where: str, name: str, table: dict) -> "DisturbanceSpec":
        kind = table.get("kind")
        common = {"kind", "start", "description"}
        if kind == "action_noise":
            _check_keys(where, table, common | {"dims", "sigma", "duration"}, common | {"dims", "sigma", "duration"})
            if float(table["sigma"]) <= 0 or int(table["duration"]) <= 0:
                raise SpecError(f"{where}: sigma and duration must be positive")
            return cls(name, kind, int(table["start"]), str(table.get("description", "")),
                       dims=tuple(int(d) for d in table["dims"]), sigma=float(table["sigma"]),
                       duration=int(table["duration"]))
        if kind == "displace":
            _check_keys(where, table, common | {"joint", "offset"}, common | {"joint", "offset"})
            offset = table["offset"]
            if not (isinstance(offset, list) and len(offset) == 3):
                raise SpecError(f"{where}.offset: expected [dx, dy, dz] in metres, got {offset!r}")
            return cls(name, kind, int(table["start"]), str(table.get("description", "")), joint=str(table["joint"]),
                       offset=tuple(float(v) for v in offset))
        raise SpecError(f"{where}: kind must be 'action_noise' or 'displace', got {kind!r}")


@dataclass(frozen=True)
class ModalitySpec:
    name: str
    obs_keys: tuple[str, ...]  # robomimic's names ("object" is robosuite's "object-state")
    cameras: tuple[str, ...] = ()
    image_size: int = 84


@dataclass(frozen=True)
class TaskSpec:
    name: str
    env_name: str
    robots: tuple[str, ...]
    horizon: int
    description: str
    env_kwargs: dict
    modalities: dict[str, ModalitySpec]
    variants: dict[str, VariantSpec]
    disturbances: dict[str, DisturbanceSpec] = field(default_factory=dict)
    frame_camera: str = "agentview"  # the camera whose frames image-based detectors see
    source: str = ""
    # [demos]: this task's demo count (n), action_noise, gripper_delay, post_success_steps,
    # max_attempts_factor; files: modality -> a robomimic dataset its policies train on instead
    demos: dict = field(default_factory=dict)
    policy: dict = field(default_factory=dict)  # [policy.<modality>]: PolicyConfig defaults of this task
    # the in-domain success rate (over 50 seeded rollouts) a policy needs before its cell is scored:
    # below it a cell's failures say little about a detector
    success_target: float = 0.5

    def disturbance(self, name: str) -> DisturbanceSpec:
        try:
            return self.disturbances[name]
        except KeyError:
            raise UnknownNameError(f"disturbance of task {self.name!r}", name, self.disturbances) from None

    @property
    def conditions(self) -> list[str]:
        """Every failure source: each variant, and each disturbance applied in-domain."""
        return list(self.variants) + [f"{IN_DOMAIN}+{d}" for d in self.disturbances]

    def split_condition(self, condition: str) -> tuple[str, str | None]:
        """'variant' or 'variant+disturbance' -> (variant, disturbance or None), both checked."""
        variant, _, disturbance = condition.partition("+")
        self.variant(variant)
        if disturbance:
            self.disturbance(disturbance)
        return variant, disturbance or None

    def variant(self, name: str) -> VariantSpec:
        try:
            return self.variants[name]
        except KeyError:
            raise UnknownNameError(f"variant of task {self.name!r}", name, self.variants) from None

    def modality(self, name: str) -> ModalitySpec:
        try:
            return self.modalities[name]
        except KeyError:
            raise UnknownNameError("modality", name, self.modalities) from None

    @property
    def ood_variants(self) -> list[str]:
        return [n for n, v in self.variants.items() if v.is_ood]

    @classmethod
    def parse(cls, table: dict, source: str = "") -> "TaskSpec":
        where = source or "task file"
        allowed = {"name", "env_name", "robots", "horizon", "description", "env_kwargs", "modalities", "variants",
                   "disturbances", "frame_camera", "demos", "policy", "success_target"}
        _check_keys(where, table, allowed, {"name", "env_name", "robots", "horizon", "modalities", "variants"})
        name = str(table["name"])
        horizon = table["horizon"]
        if not isinstance(horizon, int) or horizon <= 0:
            raise SpecError(f"{where}: horizon must be a positive integer, got {horizon!r}")

        modalities = {}
        for mod_name, mod in table["modalities"].items():
            if mod_name not in MODALITIES:
                raise SpecError(f"{where}: unknown modality {mod_name!r}; known: {list(MODALITIES)}")
            _check_keys(f"{where}.modalities.{mod_name}", mod, {"obs_keys", "cameras", "image_size"}, {"obs_keys"})
            if mod_name == "image" and not mod.get("cameras"):
                raise SpecError(f"{where}.modalities.image: needs at least one camera")
            modalities[mod_name] = ModalitySpec(
                mod_name, tuple(mod["obs_keys"]), tuple(mod.get("cameras", ())), int(mod.get("image_size", 84))
            )

        raw_variants = dict(table["variants"])
        if IN_DOMAIN not in raw_variants:
            raise SpecError(f"{where}: every task needs a [variants.{IN_DOMAIN}] table")
        variants = {}
        for var_name, var in raw_variants.items():
            if var_name != IN_DOMAIN and not var_name.startswith("ood_"):
                raise SpecError(f"{where}: variant {var_name!r} must be '{IN_DOMAIN}' or start with 'ood_'")
            if "compose" in var:
                continue
            variants[var_name] = VariantSpec.parse(f"{where}.variants.{var_name}", var_name, var)
        if variants[IN_DOMAIN].placements or variants[IN_DOMAIN].materials or variants[IN_DOMAIN].env_name:
            raise SpecError(f"{where}: {IN_DOMAIN} must be the unchanged environment; put changes in ood_* variants")
        # Composed variants: explicit `compose = [...]`, else ood_all = every Table 5 change.
        composed = {n: v for n, v in raw_variants.items() if "compose" in v}
        table5 = [n for n, v in variants.items() if v.table5]
        if OOD_ALL not in raw_variants and len(table5) > 1:
            composed[OOD_ALL] = {"compose": table5, "description": "all of the paper's Table 5 changes together"}
        for var_name, var in composed.items():
            vwhere = f"{where}.variants.{var_name}"
            _check_keys(vwhere, var, {"compose", "description"}, {"compose"})
            parts = []
            for part in var["compose"]:
                if part not in variants:
                    raise SpecError(f"{vwhere}.compose: unknown variant {part!r}; known: {sorted(variants)}")
                parts.append(variants[part])
            variants[var_name] = VariantSpec.compose(vwhere, var_name, parts, str(var.get("description", "")))

        demos = dict(table.get("demos", {}))
        _check_keys(f"{where}.demos", demos, {"action_noise", "gripper_delay", "n", "post_success_steps",
                                               "max_attempts_factor", "files"})
        files = demos.get("files", {})
        if not isinstance(files, dict) or set(files) - set(modalities) or not all(isinstance(v, str) for v in files.values()):
            raise SpecError(f"{where}.demos.files must map modalities ({', '.join(modalities)}) to robomimic dataset "
                            f"paths, e.g. files = {{ low_dim = \"~/robomimic/lift/ph/low_dim_v15.hdf5\" }}; got {files!r}")
        # a relative path is relative to the task file, as a user reads it
        here = Path(source).parent if source else Path.cwd()
        demos["files"] = {m: str(here / Path(v).expanduser()) for m, v in files.items()}
        if not demos["files"]:
            del demos["files"]
        delay = demos.get("gripper_delay", 0)
        if not isinstance(delay, int) or isinstance(delay, bool) or delay < 0:
            raise SpecError(f"{where}.demos.gripper_delay must be an integer >= 0 (steps), got {delay!r}")
        if not isinstance(demos.get("action_noise", 0.0), (int, float)) or demos.get("action_noise", 0.0) < 0:
            raise SpecError(f"{where}.demos.action_noise must be a number >= 0, got {demos['action_noise']!r}")
        for key in ("n", "post_success_steps", "max_attempts_factor"):
            if not isinstance(demos.get(key, 1), int) or demos.get(key, 1) < 1:
                raise SpecError(f"{where}.demos.{key} must be a positive integer, got {demos[key]!r}")
        policy = {}
        for mod_name, overrides in table.get("policy", {}).items():
            if mod_name not in modalities:
                raise SpecError(f"{where}.policy: {mod_name!r} is not a modality of this task; known: {list(modalities)}")
            if not isinstance(overrides, dict):
                raise SpecError(f"{where}.policy.{mod_name} must be a table of PolicyConfig fields")
            # the keys are checked against PolicyConfig by pipeline.policy_config (no torch import here)
            policy[mod_name] = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}

        target = table.get("success_target", 0.5)
        if isinstance(target, bool) or not isinstance(target, (int, float)) or not 0 < target <= 1:
            raise SpecError(f"{where}: success_target must be a number in (0, 1], got {target!r}")
        disturbances = {
            d_name: DisturbanceSpec.parse(f"{where}.disturbances.{d_name}", d_name, d)
            for d_name, d in table.get("disturbances", {}).items()
        }
        return cls(
            name=name,
            env_name=str(table["env_name"]),
            robots=tuple(table["robots"]),
            horizon=horizon,
            description=str(table.get("description", "")),
            env_kwargs=dict(table.get("env_kwargs", {})),
            modalities=modalities,
            variants=variants,
            disturbances=disturbances,
            frame_camera=str(table.get("frame_camera", "agentview")),
            source=source,
            demos=demos,
            policy=policy,
            success_target=float(target),
        )


def load_task_file(path: str | os.PathLike) -> TaskSpec:
    """Parse one task file (TOML) and register its task; a task of the same name is replaced."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"task file {str(path)!r} does not exist")
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"task file {str(path)!r} is not valid TOML: {exc}") from exc
    spec = TaskSpec.parse(table, source=str(path))
    # Built-ins first: loaded lazily afterwards, they would silently undo a file that overrides one.
    TASKS.ensure_loaded()
    TASKS.add(spec.name, spec, replace=True)
    return spec


def _load_builtin_tasks() -> None:
    for entry in sorted(resources.files("fgbench.tasks").iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            with resources.as_file(entry) as path:
                load_task_file(path)
    # Extra task files named in FGBENCH_TASK_FILES (os.pathsep-separated) add to or override the built-ins.
    for extra in filter(None, os.environ.get("FGBENCH_TASK_FILES", "").split(os.pathsep)):
        load_task_file(extra)


TASKS: Registry[TaskSpec] = Registry("task", loader=_load_builtin_tasks)


def get_task(name: str) -> TaskSpec:
    return TASKS.get(name)
