"""Content-addressed artifacts: every stage's output lives under a hash of its config and inputs.

A changed config or input changes the hash, so only what depends on it is recomputed, and a run
that was interrupted simply finds the artifacts it already finished.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, is_dataclass
from pathlib import Path


def cache_root() -> Path:
    """FGBENCH_CACHE, else .fgbench_cache in the current directory."""
    return Path(os.environ.get("FGBENCH_CACHE", ".fgbench_cache"))


def _canonical(obj):
    if is_dataclass(obj):
        return _canonical(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def config_hash(*parts) -> str:
    """A short stable hash of JSON-able parts (dataclasses, dicts, lists, numbers, strings)."""
    text = json.dumps([_canonical(p) for p in parts], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def file_hash(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes (first 16 hex digits), memoised on (path, size, mtime)."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _FILE_HASHES:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _FILE_HASHES[key] = h.hexdigest()[:16]
    return _FILE_HASHES[key]


_FILE_HASHES: dict[tuple, str] = {}


def artifact_path(stage: str, name: str, *parts, suffix: str = ".hdf5") -> Path:
    """Where `stage`'s artifact for (parts) lives: <cache>/<stage>/<name>-<hash><suffix>."""
    return cache_root() / stage / f"{name}-{config_hash(stage, *parts)}{suffix}"


def entries(stage: str | None = None) -> list[dict]:
    """Every artifact in the cache (optionally one stage's): stage, name, path, bytes, mtime, and
    whether it is an unfinished write (`*.partial`, left behind by a killed run). A folder (the
    checkpointed attempts of unfinished demos) is one entry of its files' total size."""
    root = cache_root()
    out = []
    for stage_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        if stage and stage_dir.name != stage:
            continue
        for path in sorted(stage_dir.iterdir()):
            if path.is_file():
                st = path.stat()
                out.append({"stage": stage_dir.name, "name": path.name, "path": path, "bytes": st.st_size,
                            "mtime": st.st_mtime, "partial": path.name.endswith(".partial")})
            elif path.is_dir():
                files = [f.stat() for f in path.rglob("*") if f.is_file()]
                out.append({"stage": stage_dir.name, "name": path.name + "/", "path": path,
                            "bytes": sum(f.st_size for f in files),
                            "mtime": max((f.st_mtime for f in files), default=path.stat().st_mtime), "partial": False})
    return out


def gc(older_than_days: float | None = None, stage: str | None = None, dry_run: bool = False,
       now: float | None = None) -> list[dict]:
    """Delete unfinished writes, and (with `older_than_days`) artifacts written longer ago than that.
    Anything deleted is recomputed by the next run that needs it. Returns what was (or would be) removed."""
    import time

    now = time.time() if now is None else now
    doomed = [e for e in entries(stage)
              if e["partial"] or (older_than_days is not None and now - e["mtime"] > older_than_days * 86400)]
    if not dry_run:
        for e in doomed:
            if e["path"].is_dir():
                shutil.rmtree(e["path"], ignore_errors=True)
            else:
                e["path"].unlink(missing_ok=True)
    return doomed
