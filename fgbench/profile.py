"""Run profiles: how big a benchmark run is. Each profile is a TOML file in fgbench/profiles/."""

from __future__ import annotations

import os

import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources

from fgbench.errors import SpecError
from fgbench.registry import Registry


SPLITS = {
    "test": "the benchmark's results: every table, the leaderboard",
    "dev": "a development split, for choosing a detector's settings; never a result",
}


def results_name(profile: str, split: str = "test") -> str:
    """results/<this>: a profile's results folder on a split."""
    if split not in SPLITS:
        raise SpecError(f"split {split!r} unknown; choose from {sorted(SPLITS)}")
    return profile if split == "test" else f"{profile}-{split}"


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    low_dim_tasks: tuple[str, ...]
    image_tasks: tuple[str, ...] = ()
    detectors: tuple[str, ...] = ("failguard", "mahalanobis", "knn", "episode_length", "random")
    detector_seeds: int = 3
    demos: int | None = None  # expert demos per policy (None: each task's own, tasks/<task>.toml [demos] n, else 50)
    train_rollouts: int = 50  # in-domain rollouts; detectors train on their successes
    calib_rollouts: int = 40  # in-domain rollouts; their successes calibrate the threshold
    # Where set, the calibration rollouts grow in seeded batches of calib_rollouts until their
    # successes give a finite threshold at alpha (19 at 0.05; a weak policy's 40 rollouts may hold
    # fewer, and then no alarm ever fires) or calib_cap rollouts (protocols.common.calib_stop).
    calib_cap: int | None = None
    test_rollouts: int = 30  # per condition (where test_cap is set: per batch)
    # Adaptive test sets: where set, a condition's test rollouts grow in seeded batches of
    # test_rollouts until both classes reach the pool floor (protocols.common.MIN_CLASS_COUNT), the
    # condition holds test_cap rollouts, or its outcomes so far say the cap cannot get there
    # (protocols.common.batch_stop). None: test_rollouts per condition, one batch.
    test_cap: int | None = None
    record_frames: bool = False  # detector-camera frames for low_dim rollouts (image detectors need them)
    sim: str | None = None  # control-step path, "fast" or "reference"; None: --sim / FGBENCH_SIM, else fast
    alpha: float = 0.05  # nominal false-alarm rate of the calibrated threshold
    # Diagnostic, not the headline: AUROC/AUPRC also with the first `warmup_steps` steps left out of
    # the max, and the fraction of rollouts whose max falls in them (0 = skip). Partial windows and
    # the variable start of an episode can decide "max over time" on their own.
    warmup_steps: int = 16
    horizon: dict = field(default_factory=dict)  # task -> fixed rollout length, if not the task's
    detector_config: dict = field(default_factory=dict)  # detector -> constructor overrides
    policy_config: dict = field(default_factory=dict)  # modality -> PolicyConfig overrides
    # policies per cell, trained on the same demos with training seeds 0..policy_seeds-1 (added to
    # a policy_config seed); every protocol runs on each, and tables report the spread over them
    policy_seeds: int = 1
    # the other protocols `run --all` runs, each on "task/modality" cells
    ablation_cells: tuple[str, ...] = ()  # each ablation detector's ablations on these cells
    ablation_detectors: tuple[str, ...] = ("failguard",)  # FailGuard's is the paper's Table 4
    ablation_seeds: int = 1
    restart_cells: tuple[str, ...] = ()
    restart_detectors: tuple[str, ...] = ("failguard",)
    restart_seeds: int = 1  # detector seeds of the restart runs (each runs its own episodes)
    timing_cells: tuple[str, ...] = ()  # every profile detector, scored after an injected shift and a slip
    measured: str = ""  # wall time of a cold `run --all` on the 2-core development machine, as measured
    # Which seeded episodes the protocols evaluate on: "test", the benchmark's results, or "dev", a
    # development split with seeds of its own, for choosing a detector's settings (results/<name>-dev).
    split: str = "test"
    source: str = ""

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise SpecError(f"profile {self.name!r}: split {self.split!r} unknown; choose from {sorted(SPLITS)}")

    @property
    def results_name(self) -> str:
        """Its folder under results/: the profile's name, with the split's suffix off the test split."""
        return results_name(self.name, self.split)

    def tasks(self, modality: str) -> tuple[str, ...]:
        return self.low_dim_tasks if modality == "low_dim" else self.image_tasks

    @staticmethod
    def cells(entries: tuple[str, ...]) -> list[tuple[str, str]]:
        """"task/modality" strings -> (task, modality) pairs."""
        out = []
        for entry in entries:
            task, sep, modality = entry.partition("/")
            if not sep or not task or modality not in ("low_dim", "image"):
                raise SpecError(f"profile cell {entry!r} must read 'task/low_dim' or 'task/image'")
            out.append((task, modality))
        return out

    @classmethod
    def parse(cls, table: dict, source: str) -> "Profile":
        allowed = {f.name for f in fields(cls)} - {"source"}
        unknown = set(table) - allowed
        if unknown:
            raise SpecError(f"{source}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
        for key in ("name", "low_dim_tasks"):
            if key not in table:
                raise SpecError(f"{source}: missing required key {key!r}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
        values.setdefault("description", "")
        profile = cls(**values, source=source)
        for entries in (profile.ablation_cells, profile.restart_cells, profile.timing_cells):
            cls.cells(entries)  # a malformed cell fails when the profile loads, not an hour into a run
        if not isinstance(profile.policy_seeds, int) or profile.policy_seeds < 1:
            raise SpecError(f"{source}: policy_seeds must be an integer >= 1 (got {profile.policy_seeds!r})")
        if profile.test_cap is not None and (not isinstance(profile.test_cap, int)
                                             or profile.test_cap < profile.test_rollouts):
            raise SpecError(f"{source}: test_cap must be an integer >= test_rollouts ({profile.test_rollouts}), "
                            f"got {profile.test_cap!r}; leave it out for fixed-size test sets")
        if profile.calib_cap is not None and (not isinstance(profile.calib_cap, int)
                                              or profile.calib_cap < profile.calib_rollouts):
            raise SpecError(f"{source}: calib_cap must be an integer >= calib_rollouts ({profile.calib_rollouts}), "
                            f"got {profile.calib_cap!r}; leave it out for a fixed-size calibration set")
        if profile.sim is not None and profile.sim not in ("fast", "reference"):
            raise SpecError(f"{source}: sim {profile.sim!r} unknown; choose from fast, reference")
        return profile

    def apply_sim(self) -> None:
        """Make this profile's `sim` the control-step path of this process and its workers, unless
        the user chose one (--sim, FGBENCH_SIM)."""
        if self.sim is not None and not os.environ.get("FGBENCH_SIM"):
            os.environ["FGBENCH_SIM"] = self.sim

    def with_overrides(self, **overrides) -> "Profile":
        from dataclasses import replace

        return replace(self, **{k: v for k, v in overrides.items() if v is not None})


def _load_builtin_profiles() -> None:
    for entry in sorted(resources.files("fgbench.profiles").iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            profile = Profile.parse(tomllib.loads(entry.read_text()), source=entry.name)
            PROFILES.add(profile.name, profile)


PROFILES: Registry[Profile] = Registry("profile", loader=_load_builtin_profiles)
