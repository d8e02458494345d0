"""The run log: one timestamped line per stage (start, end, seconds), in a file beside the results
(`results/<profile>/logs/run-<UTC time>.log`), so a long run says afterwards where its time went.
Stages mark themselves with `stage(...)`; the CLI opens the file. Without an open log the lines go
nowhere (INFO is below the root logger's default level)."""

from __future__ import annotations

import contextlib
import logging
import time
from datetime import datetime, timezone
from pathlib import Path

logger = logging.getLogger("fgbench")


def open_log(directory: Path, command: str) -> Path:
    """Start logging this process's stages to a new file in `directory`; returns its path."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"run-{datetime.now(timezone.utc):%Y%m%dT%H%M%S%fZ}.log"
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%Y-%m-%dT%H:%M:%S"))
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.info("command: %s", command)
    return path


def close_log(path: Path) -> None:
    for handler in list(logger.handlers):
        if isinstance(handler, logging.FileHandler) and Path(handler.baseFilename) == Path(path).resolve():
            logger.removeHandler(handler)
            handler.close()
    if not logger.handlers:
        logger.setLevel(logging.NOTSET)


@contextlib.contextmanager
def stage(what: str):
    """Log the start and end (with seconds) of `what`; a stage that raises is logged as failed."""
    start = time.perf_counter()
    logger.info("start %s", what)
    try:
        yield
    except BaseException as exc:
        logger.info("FAILED %s after %.1f s: %s", what, time.perf_counter() - start, exc)
        raise
    logger.info("done  %s (%.1f s)", what, time.perf_counter() - start)
