"""Run profiles: how big a benchmark run is. Each profile is a TOML file in fgbench/profiles/."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources

from fgbench.errors import SpecError
from fgbench.registry import Registry


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    low_dim_tasks: tuple[str, ...]
    image_tasks: tuple[str, ...]
    detector_seeds: int
    source: str = ""

    @classmethod
    def parse(cls, table: dict, source: str) -> "Profile":
        allowed = {"name", "description", "low_dim_tasks", "image_tasks", "detector_seeds"}
        unknown = set(table) - allowed
        if unknown:
            raise SpecError(f"{source}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
        try:
            return cls(
                name=str(table["name"]),
                description=str(table.get("description", "")),
                low_dim_tasks=tuple(table["low_dim_tasks"]),
                image_tasks=tuple(table.get("image_tasks", ())),
                detector_seeds=int(table.get("detector_seeds", 3)),
                source=source,
            )
        except KeyError as exc:
            raise SpecError(f"{source}: missing required key {exc}") from None


def _load_builtin_profiles() -> None:
    for entry in sorted(resources.files("fgbench.profiles").iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            profile = Profile.parse(tomllib.loads(entry.read_text()), source=entry.name)
            PROFILES.add(profile.name, profile)


PROFILES: Registry[Profile] = Registry("profile", loader=_load_builtin_profiles)
