"""The one interface every failure detector implements, and the detector registry.

A detector is fitted on success rollouts only (unless it declares itself an oracle), then monitors
an episode step by step: `reset()` at the start, `step(frame) -> score` once per control step, a
higher score meaning "more likely to fail". `score(rollout)` scores a recorded episode and must give
exactly the streamed numbers; the default implementation streams.

Register a detector with `@register_detector("name")`. A package outside fgbench registers its own
through the entry-point group `fgbench.detectors`, pointing either at the class or at a module that
registers on import::

    [project.entry-points."fgbench.detectors"]
    my_detector = "my_package.detector:MyDetector"

The contract, beyond the four methods:
  * What it needs from the protocol is declared on the class (`consumes`, `needs_failures`,
    `needs_pretrained_weights`, `is_sanity`) and read only through `traits(**config)`; a detector
    whose needs depend on its config (an `input` option, say) overrides `traits`, never sets these
    on an instance.
  * `__init__(seed, **config)` gets the profile's `[detector_config.<name>]` table; pass `**config`
    on to `super().__init__` so `self.config` holds it. Everything random derives from `seed`.
  * A fitted detector is pickled: the fit is cached as a pickle and loaded by worker processes
    (restart episodes, parallel evaluation). Keep lambdas, open files and generators out of its
    attributes, or implement `__getstate__`.
  * Used before `fit`, `step` and `score` raise an FgbenchError that says to call fit() first.
  * A step's score depends only on the steps up to it. `fgbench.testing.check_detector` checks all
    of this on synthetic rollouts.
"""

from __future__ import annotations

import abc
import importlib
import pkgutil
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Literal, Sequence, get_args

import numpy as np

from fgbench.data import Frame, Rollout
from fgbench.registry import Registry

if TYPE_CHECKING:
    from fgbench.figures import FigureContext, FigureEntry

Consumes = Literal["features", "low_dim", "images", "action_chunks"]
CONSUMES: tuple[str, ...] = get_args(Consumes)


@dataclass(frozen=True)
class Traits:
    """What a configured detector needs from the protocol (see `Detector.traits`)."""

    consumes: Consumes
    needs_failures: bool
    needs_pretrained_weights: bool
    is_sanity: bool

    @property
    def kind(self) -> str:
        """"sanity" (a reference floor), "oracle" (trains on failures too) or "method"."""
        return "sanity" if self.is_sanity else "oracle" if self.needs_failures else "method"


class Detector(abc.ABC):
    #: set by @register_detector
    name: ClassVar[str] = ""
    #: what `step` reads from a Frame: policy features [h, a], raw low-dim obs, camera images, or
    #: the action chunks of a policy that predicts several actions per step
    consumes: ClassVar[Consumes] = "features"
    #: needs pretrained weights (CLIP, SAM) that may be absent on a machine
    needs_pretrained_weights: ClassVar[bool] = False
    #: an oracle that trains on real failures too (e.g. FailGuard's "mixed data" ablation)
    needs_failures: ClassVar[bool] = False
    #: a sanity reference (episode_length, random), not a method
    is_sanity: ClassVar[bool] = False
    #: its paper's ablations: name -> the config change that makes it (run by the ablation protocol)
    ablations: ClassVar[dict[str, dict]] = {}

    def __init__(self, seed: int = 0, **config):
        self.seed = int(seed)
        self.config = config

    @classmethod
    def traits(cls, **config) -> Traits:
        """The class's declared needs, for this config. The one way the protocols read them;
        override when one depends on the config."""
        return Traits(cls.consumes, cls.needs_failures, cls.needs_pretrained_weights, cls.is_sanity)

    @classmethod
    def unavailable_reason(cls, **config) -> str | None:
        """Why this detector cannot run here (e.g. weights missing), or None if it can."""
        return None

    @abc.abstractmethod
    def fit(self, train: Sequence[Rollout]) -> None:
        """Learn from training rollouts (successes only, unless `needs_failures`)."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget the current episode; called before its first step."""

    @abc.abstractmethod
    def step(self, frame: Frame) -> float:
        """Score one control step given everything seen since `reset()`."""

    def score(self, rollout: Rollout) -> np.ndarray:
        """Per-step scores of a recorded episode, equal to streaming it through reset/step."""
        self.reset()
        return np.array([self.step(f) for f in rollout.frames_iter()], dtype=np.float64)

    def figures(self, context: FigureContext) -> list[FigureEntry]:
        """The fitted detector's own figures of one cell for `fgbench report` (fgbench.figures)."""
        return []


def _load_builtin_detectors() -> None:
    import fgbench.baselines as pkg

    # modules and packages alike (a package's __init__ imports the module that registers)
    for info in pkgutil.iter_modules(pkg.__path__):
        importlib.import_module(f"{pkg.__name__}.{info.name}")


DETECTORS: Registry[type[Detector]] = Registry(
    "detector", entry_point_group="fgbench.detectors", loader=_load_builtin_detectors
)


def register_detector(name: str):
    """Class decorator: register a Detector subclass under `name`."""

    def decorate(cls: type[Detector]) -> type[Detector]:
        if not (isinstance(cls, type) and issubclass(cls, Detector)):
            raise TypeError(f"@register_detector({name!r}) must decorate a subclass of fgbench.detector.Detector")
        cls.name = name
        return DETECTORS.add(name, cls)

    return decorate


def get_detector(name: str) -> type[Detector]:
    return DETECTORS.get(name)
