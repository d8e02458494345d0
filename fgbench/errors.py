"""Errors fgbench raises for bad input. Each message names the problem and how to fix it."""


class FgbenchError(Exception):
    """Base class: the CLI prints these as a one-line error instead of a traceback."""


class UnknownNameError(FgbenchError, KeyError):
    """A task, variant, modality, detector or profile name that is not registered."""

    def __init__(self, kind: str, name: str, known):
        self.kind, self.name, self.known = kind, name, sorted(known)
        listing = ", ".join(self.known) if self.known else "(none registered)"
        super().__init__(f"unknown {kind} {name!r}; known {kind}s: {listing}")

    def __str__(self) -> str:  # KeyError would otherwise wrap the message in quotes
        return self.args[0]

    def __reduce__(self):  # rebuilt from its own fields when a worker process sends it back
        return type(self), (self.kind, self.name, self.known)


class SpecError(FgbenchError, ValueError):
    """A task or profile file that does not follow the schema."""


def one_line(exc: BaseException, limit: int = 500) -> str:
    """An exception as the one-line reason of a results row: fgbench's own messages as they are,
    anything else prefixed with its type (a detector's own bug: `ZeroDivisionError: ...`)."""
    message = " ".join(str(exc).split()) or type(exc).__name__
    if not isinstance(exc, FgbenchError):
        message = f"{type(exc).__name__}: {message}"
    return message[:limit]
