"""Content-addressed artifacts: every stage's output lives under a hash of its config and inputs.

A changed config or input changes the hash, so only what depends on it is recomputed, and a run
that was interrupted simply finds the artifacts it already finished.

Every artifact is made through `ensure`, which is safe for several runs sharing one cache (on one
machine, or on a filesystem shared by several):

- The maker holds a lock beside the entry (`<entry>.lock`, naming its host, pid and the process's
  start time) from before it computes until the finished file is renamed into place; another run
  that needs the same entry waits for it and then reads it, so each artifact is computed once. A
  lock whose process is gone (same host), or whose heartbeat stopped (another host), is broken
  with a notice.
- Beside each finished entry, `<entry>.meta.json` records its sha256 and size, who made it and
  when, and what its making measured (wall-clock seconds, which would otherwise make the
  artifact's own bytes differ from one making to the next).
- An entry is verified when it is used: one whose size or hash does not match its record, or
  that cannot be opened, is moved aside (`<entry>.damaged-<UTC time>`, kept for a look, removed
  by `fgbench cache gc`) with a one-line notice, and made again. `fgbench cache verify` checks
  every entry.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import socket
import sys
import tempfile
import threading
import time
from dataclasses import asdict, is_dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterator

META_SUFFIX = ".meta.json"
LOCK_SUFFIX = ".lock"
BREAK_SUFFIX = ".break"  # held for a moment by whoever breaks a stale lock, so only one does
DAMAGED_TAG = ".damaged-"
PARTIAL_SUFFIX = ".partial"
HEARTBEAT_SECONDS = 15.0
# A lock of another host whose heartbeat is older than this is abandoned (its pid cannot be
# checked from here); generous, since clocks on a shared filesystem may disagree a little.
STALE_SECONDS = 180.0
POLL_SECONDS = 0.5

logger = logging.getLogger("fgbench")


def cache_root() -> Path:
    """FGBENCH_CACHE, else .fgbench_cache in the current directory."""
    return Path(os.environ.get("FGBENCH_CACHE", ".fgbench_cache"))


def notice(message: str) -> None:
    """A one-line notice on stderr and in the run log: something the cache did on its own."""
    logger.info("notice: %s", message)
    print(f"fgbench: {message}", file=sys.stderr, flush=True)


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


def sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes (hex), memoised on (path, size, mtime)."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _FILE_HASHES:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _FILE_HASHES[key] = h.hexdigest()
    return _FILE_HASHES[key]


_FILE_HASHES: dict[tuple, str] = {}


def file_hash(path: str | os.PathLike) -> str:
    """The first 16 hex digits of a file's sha256: what cache keys and result rows name it by."""
    return sha256(path)[:16]


def artifact_path(stage: str, name: str, *parts, suffix: str = ".hdf5") -> Path:
    """Where `stage`'s artifact for (parts) lives: <cache>/<stage>/<name>-<hash><suffix>."""
    return cache_root() / stage / f"{name}-{config_hash(stage, *parts)}{suffix}"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=PARTIAL_SUFFIX, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp makes the file 0600; a finished artifact gets the permissions of any new file
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# ---------------------------------------------------------------------------------------------
# Making an artifact once
def ensure(path: str | os.PathLike, make: Callable[[Path], dict | None], force: bool = False) -> Path:
    """The artifact at `path`, made by `make(tmp)` (which writes it to the temporary path `tmp` and
    may return a dict of measurements for its record) when it is missing, damaged, or `force`.
    Runs sharing the cache make it once: the others wait for the lock and then use it."""
    path = Path(path)
    if not force and check(path) is None:
        return path
    with lock(path):
        if must_make(path, force):  # another run may have made it while this one waited
            publish(path, make)
    return path


def must_make(path: str | os.PathLike, force: bool = False) -> bool:
    """Whether the entry at `path` is to be made: forced, missing, or damaged (then moved aside).
    Ask while holding its lock."""
    if force:
        return True
    problem = check(path)
    if problem not in (None, MISSING):
        move_aside(path, problem)
    return problem is not None


def publish(path: str | os.PathLike, make: Callable[[Path], dict | None]) -> Path:
    """Make the entry at `path` with `make(tmp)` and put it in place with its record. Hold its lock."""
    path = Path(path)
    start = time.perf_counter()
    with atomic_path(path) as tmp:
        measured = make(tmp) or {}
        # the record goes first: a crash before the rename leaves a record without its entry
        # (harmless), never an entry without its record
        write_meta(path, {"sha256": sha256(tmp), "bytes": tmp.stat().st_size, **_maker(),
                          "seconds": round(time.perf_counter() - start, 3), "measured": measured})
    return path


def meta_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + META_SUFFIX)


def read_meta(path: str | os.PathLike) -> dict:
    """The record of a finished entry ({} for one made before records existed, or outside the cache)."""
    try:
        return json.loads(meta_path(path).read_text())
    except (OSError, ValueError):
        return {}


def write_meta(path: str | os.PathLike, meta: dict) -> None:
    with atomic_path(meta_path(path)) as tmp:
        tmp.write_text(json.dumps(meta, indent=1, sort_keys=True))


def measured(path: str | os.PathLike, key: str, default=None):
    """What the making of the entry at `path` measured under `key` (see `ensure`)."""
    return read_meta(path).get("measured", {}).get(key, default)


def _maker() -> dict:
    from fgbench import __version__

    return {"made": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "host": socket.gethostname(),
            "pid": os.getpid(), "fgbench": __version__}


# ---------------------------------------------------------------------------------------------
# Verification
MISSING = "missing"


def check(path: str | os.PathLike) -> str | None:
    """None when the entry at `path` is whole; otherwise why not (MISSING when there is none).
    An entry with a record must match its size and sha256; one without (made before records
    existed) must open, and is then given a record."""
    path = Path(path)
    if not path.is_file():
        return MISSING
    meta = read_meta(path)
    if "sha256" in meta:
        size = path.stat().st_size
        if size != meta["bytes"]:
            return f"{size} bytes, its record says {meta['bytes']}"
        digest = sha256(path)
        if digest != meta["sha256"]:
            return f"sha256 {digest[:16]}..., its record says {meta['sha256'][:16]}..."
        return None
    problem = _opens(path)
    if problem is None:
        write_meta(path, {"sha256": sha256(path), "bytes": path.stat().st_size, **_maker(), "adopted": True})
    return problem


def _opens(path: Path) -> str | None:
    """None if the file opens as what its suffix says it is, else the error."""
    import pickle
    import zipfile

    try:
        if path.suffix == ".hdf5":
            import h5py

            with h5py.File(path, "r") as f:
                f.visit(lambda _: None)
        elif path.suffix in (".pt", ".npz"):  # torch checkpoints and numpy archives are zip files
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
                if bad is not None:
                    return f"member {bad} is corrupt"
        elif path.suffix == ".pkl":
            with open(path, "rb") as f:  # our own cache artifact
                pickle.load(f)
        elif path.suffix == ".json":
            json.loads(path.read_text())
    except Exception as exc:  # noqa: BLE001 - any failure to open is the answer
        return f"cannot be opened ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
    return None


def move_aside(path: str | os.PathLike, problem: str) -> Path:
    """Rename a damaged entry (and its record) out of the way, with a notice; returns where it went."""
    path = Path(path)
    target = path.with_name(f"{path.name}{DAMAGED_TAG}{datetime.now(timezone.utc):%Y%m%dT%H%M%S%fZ}")
    os.replace(path, target)
    with contextlib.suppress(FileNotFoundError):
        os.replace(meta_path(path), meta_path(target))
    notice(f"cache entry {path} is damaged ({problem}); moved it aside to {target.name} and making it again")
    return target


def verify(stage: str | None = None, dry_run: bool = False) -> list[dict]:
    """Check every finished entry of the cache (optionally one stage's); damaged ones are moved
    aside unless `dry_run`. Returns the damaged entries with their problem."""
    damaged = []
    for e in entries(stage):
        if e["partial"] or e["damaged"] or e["locked"] or e["path"].is_dir():
            continue
        problem = check(e["path"])
        if problem is not None:
            damaged.append({**e, "problem": problem})
            if not dry_run:
                move_aside(e["path"], problem)
    return damaged


# ---------------------------------------------------------------------------------------------
# Locks
def lock_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + LOCK_SUFFIX)


def _start_time(pid: int) -> str | None:
    """A process's start time (clock ticks since boot, from /proc): with the pid, it tells a
    process from a later one that reuses its pid. None where /proc has no such process."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _me() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(), "started": _start_time(os.getpid())}


def _read_owner(lock: Path) -> dict | None:
    try:
        return json.loads(lock.read_text())
    except (OSError, ValueError):
        return None  # vanished, or just created and not yet written


def _why_stale(lock: Path, owner: dict | None) -> str | None:
    """Why the lock's owner is known to be gone, or None while it may still be working."""
    age = time.time() - lock.stat().st_mtime
    if owner is None:  # a maker died between creating the lock and writing its name in it
        return f"it names no owner and is {age:.0f} s old" if age > STALE_SECONDS else None
    if owner.get("host") == socket.gethostname():
        pid = int(owner.get("pid", -1))
        if pid <= 0:
            return f"it names no process ({pid})"
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return f"its process {pid} is gone"
        except PermissionError:  # alive, someone else's
            pass
        started = _start_time(pid)
        if owner.get("started") and started is not None and started != owner["started"]:
            return f"its process {pid} is gone (the pid now belongs to a later process)"
        return None
    if age > STALE_SECONDS:
        return f"its owner on {owner.get('host')} has not renewed it for {age:.0f} s"
    return None


def _break(lock: Path, owner: dict | None, why: str) -> None:
    """Remove a stale lock unless it changed meanwhile; one breaker at a time."""
    guard = lock.with_name(lock.name + BREAK_SUFFIX)
    try:
        fd = os.open(guard, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        with contextlib.suppress(FileNotFoundError):
            if time.time() - guard.stat().st_mtime > STALE_SECONDS:  # its breaker died in that moment
                guard.unlink()
        return
    try:
        if lock.exists() and _read_owner(lock) == owner:
            lock.unlink()
            who = f"{owner.get('host')} pid {owner.get('pid')}" if owner else "an unknown owner"
            notice(f"broke a stale lock on {lock.name[:-len(LOCK_SUFFIX)]} held by {who}: {why}")
    finally:
        os.close(fd)
        guard.unlink(missing_ok=True)


def _heartbeat(lock: Path, stop: threading.Event) -> None:
    while not stop.wait(HEARTBEAT_SECONDS):
        with contextlib.suppress(OSError):
            os.utime(lock)


@contextlib.contextmanager
def locks(paths) -> Iterator[None]:
    """Hold the locks of several entries, taken in sorted order (so two runs cannot deadlock)."""
    with contextlib.ExitStack() as stack:
        for path in sorted({Path(p) for p in paths}):
            stack.enter_context(lock(path))
        yield


@contextlib.contextmanager
def lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold the lock of the entry at `path` for the block: wait while a live run holds it, break
    it when its run is gone, renew it while held."""
    lock_file = lock_path(path)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    me = _me()
    told = None
    while True:
        try:
            fd = os.open(lock_file, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _read_owner(lock_file)
            try:
                why = _why_stale(lock_file, owner)
            except FileNotFoundError:  # released just now
                continue
            if why is not None:
                _break(lock_file, owner, why)
                continue
            if owner is not None and owner != told:
                notice(f"waiting for {owner.get('host')} pid {owner.get('pid')}, which is making "
                       f"{Path(path).name} (lock {lock_file})")
                told = owner
            time.sleep(POLL_SECONDS)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(lock_file, stop), name="cache-lock-heartbeat", daemon=True)
    beat.start()
    try:
        yield
    finally:
        stop.set()
        beat.join()
        if _read_owner(lock_file) == me:
            lock_file.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------
# Listing and pruning
def _is_bookkeeping(name: str) -> bool:
    return name.endswith((META_SUFFIX, LOCK_SUFFIX, BREAK_SUFFIX))


def entries(stage: str | None = None) -> list[dict]:
    """Every artifact in the cache (optionally one stage's): stage, name, path, bytes, mtime, and
    whether it is an unfinished write (`*.partial`, left behind by a killed run), a damaged entry
    moved aside, or being made right now (locked). A folder (the checkpointed attempts of
    unfinished demos) is one entry of its files' total size. Records and locks are not entries."""
    root = cache_root()
    out = []
    for stage_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        if stage and stage_dir.name != stage:
            continue
        for path in sorted(stage_dir.iterdir()):
            if _is_bookkeeping(path.name):
                continue
            common = {"stage": stage_dir.name, "path": path, "partial": path.name.endswith(PARTIAL_SUFFIX),
                      "damaged": DAMAGED_TAG in path.name, "locked": lock_path(path).exists()}
            if path.is_file():
                st = path.stat()
                out.append({**common, "name": path.name, "bytes": st.st_size, "mtime": st.st_mtime})
            elif path.is_dir():
                files = [f.stat() for f in path.rglob("*") if f.is_file()]
                out.append({**common, "name": path.name + "/", "bytes": sum(f.st_size for f in files),
                            "mtime": max((f.st_mtime for f in files), default=path.stat().st_mtime)})
    return out


def gc(older_than_days: float | None = None, stage: str | None = None, dry_run: bool = False,
       now: float | None = None) -> list[dict]:
    """Delete unfinished writes, damaged entries moved aside and stale locks (of runs that are
    gone), and (with `older_than_days`) artifacts written longer ago than that; entries being made
    are left alone. Anything deleted is recomputed by the next run that needs it. Returns what
    was (or would be) removed."""
    now = time.time() if now is None else now
    root = cache_root()
    stale = []
    for lock_file in sorted(root.glob("*/*" + LOCK_SUFFIX)) if root.is_dir() else []:
        if stage and lock_file.parent.name != stage:
            continue
        with contextlib.suppress(FileNotFoundError):
            if _why_stale(lock_file, _read_owner(lock_file)) is not None:
                stale.append({"stage": lock_file.parent.name, "name": lock_file.name, "path": lock_file,
                              "bytes": lock_file.stat().st_size, "partial": False, "damaged": False, "locked": False})
    if not dry_run:
        for e in stale:
            e["path"].unlink(missing_ok=True)
    doomed = [e for e in entries(stage) if not e["locked"] and (
        e["partial"] or e["damaged"] or (older_than_days is not None and now - e["mtime"] > older_than_days * 86400))]
    if not dry_run:
        for e in doomed:
            if e["path"].is_dir():
                shutil.rmtree(e["path"], ignore_errors=True)
            else:
                e["path"].unlink(missing_ok=True)
                meta_path(e["path"]).unlink(missing_ok=True)
    return stale + doomed
