"""Name -> object registries.

One generic `Registry` serves detectors, tasks and profiles alike: items are added with a decorator
(`@DETECTORS.register("name")`) or `add()`, and detector packages outside fgbench add theirs through
the `fgbench.detectors` entry-point group, loaded the first time a registry is read.
"""

from __future__ import annotations

from importlib import metadata
from typing import Callable, Generic, Iterator, TypeVar

from fgbench.errors import FgbenchError, UnknownNameError

T = TypeVar("T")


class Registry(Generic[T]):
    def __init__(self, kind: str, entry_point_group: str | None = None, loader: Callable[[], None] | None = None):
        self.kind = kind
        self._items: dict[str, T] = {}
        self._entry_point_group = entry_point_group
        self._loader = loader  # imports the built-in modules that register themselves
        self._loaded = False

    def add(self, name: str, item: T, *, replace: bool = False) -> T:
        if not name or not name.replace("_", "").replace("-", "").isalnum():
            raise FgbenchError(f"invalid {self.kind} name {name!r}: use letters, digits, '_' or '-'")
        if name in self._items and not replace and self._items[name] is not item:
            raise FgbenchError(f"{self.kind} {name!r} is already registered; pick another name or pass replace=True")
        self._items[name] = item
        return item

    def register(self, name: str, *, replace: bool = False) -> Callable[[T], T]:
        """Decorator form of `add`."""

        def decorate(item: T) -> T:
            return self.add(name, item, replace=replace)

        return decorate

    def ensure_loaded(self) -> None:
        """Register the built-ins and plug-ins now (they are otherwise loaded on first use)."""
        if self._loaded:
            return
        self._loaded = True
        if self._loader is not None:
            self._loader()
        if self._entry_point_group:
            for ep in metadata.entry_points(group=self._entry_point_group):
                try:
                    obj = ep.load()
                except Exception as exc:  # a broken plug-in must not take the whole suite down
                    raise FgbenchError(
                        f"could not load {self.kind} plug-in {ep.name!r} ({ep.value}) from entry-point group "
                        f"{self._entry_point_group!r}: {exc}; fix or uninstall the package that provides it"
                    ) from exc
                # Entry points may point at the detector class itself or at a module that registers
                # itself on import; only the first case needs adding here.
                if ep.name not in self._items and not isinstance(obj, type(metadata)):
                    self.add(ep.name, obj)

    def get(self, name: str) -> T:
        self.ensure_loaded()
        try:
            return self._items[name]
        except KeyError:
            raise UnknownNameError(self.kind, name, self._items) from None

    def names(self) -> list[str]:
        self.ensure_loaded()
        return sorted(self._items)

    def __contains__(self, name: str) -> bool:
        self.ensure_loaded()
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def items(self) -> list[tuple[str, T]]:
        return [(n, self._items[n]) for n in self.names()]
