"""robomimic-layout HDF5: read, write, validate.

Layout (robomimic's, which fgbench both writes and reads)::

    data                      attrs: total (sum of num_samples), env_args (JSON)
    data/demo_<i>             attrs: num_samples (+ fgbench's per-episode attrs)
    data/demo_<i>/actions     (N, A)
    data/demo_<i>/rewards     (N,)
    data/demo_<i>/dones       (N,)
    data/demo_<i>/states      (N, S)    flattened MuJoCo state
    data/demo_<i>/obs/<key>   (N, ...)  observation before action i
    data/demo_<i>/next_obs/<key>        observation after it
    mask/<filter>             names of the demos in a split (e.g. train, valid), as bytes

Rollout files add per-episode `features` (N, K+A) = [h, a], `success` (N,) success-so-far and
`frames` (N, 84, 84, 3) of the detector camera, plus attrs (final success, variant, seed, ...).
Files are written to a temporary name and renamed, so a crash never leaves a file that looks whole,
and byte for byte the same for the same content: no timestamps in object headers, attributes in
sorted order.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import h5py
import numpy as np

from fgbench.cache import atomic_path
from fgbench.errors import FgbenchError

REQUIRED_DATASETS = ("actions", "rewards", "dones", "states")
# Frames and images compress well and dominate file size; low-dim arrays are small.
_IMAGE_OPTS = dict(compression="gzip", compression_opts=4, shuffle=True)
_NO_TIMES = dict(track_times=False)  # h5py's default today, said here so that it stays so


class DatasetError(FgbenchError):
    """A file that is not a valid robomimic-layout dataset; the message lists every problem."""


@dataclass
class Episode:
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    states: np.ndarray
    next_obs: dict[str, np.ndarray] | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # features, success, frames, ...
    attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.actions))


def _write_obs(group: h5py.Group, obs: dict[str, np.ndarray]) -> None:
    for key, value in obs.items():
        value = np.asarray(value)
        opts = _IMAGE_OPTS if value.dtype == np.uint8 and value.ndim == 4 else {}
        group.create_dataset(key, data=value, **opts, **_NO_TIMES)


def _attr(value):
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value)
    return "" if value is None else value


def write_dataset(path: str | os.PathLike, episodes: Iterable[Episode], env_args: dict,
                  masks: dict[str, list[int]] | None = None, attrs: dict | None = None,
                  link_frames_to: str | None = None) -> Path:
    """Write episodes as data/demo_0..N-1. `masks` maps a filter name to episode indices.
    `link_frames_to`: an obs key that `frames` should be a link to instead of a copy."""
    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        total = 0
        for i, ep in enumerate(episodes):
            n = len(ep)
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            for k, v in sorted(ep.attrs.items()):
                g.attrs[k] = _attr(v)
            g.create_dataset("actions", data=np.asarray(ep.actions), **_NO_TIMES)
            g.create_dataset("rewards", data=np.asarray(ep.rewards, dtype=np.float64), **_NO_TIMES)
            g.create_dataset("dones", data=np.asarray(ep.dones, dtype=np.int64), **_NO_TIMES)
            g.create_dataset("states", data=np.asarray(ep.states), **_NO_TIMES)
            _write_obs(g.create_group("obs"), ep.obs)
            if ep.next_obs is not None:
                _write_obs(g.create_group("next_obs"), ep.next_obs)
            for k, v in ep.extra.items():
                if k == "frames" and link_frames_to and link_frames_to in ep.obs:
                    g["frames"] = h5py.SoftLink(f"/data/demo_{i}/obs/{link_frames_to}")
                    continue
                v = np.asarray(v)
                g.create_dataset(k, data=v, **(_IMAGE_OPTS if v.dtype == np.uint8 and v.ndim == 4 else {}), **_NO_TIMES)
            total += n
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(env_args, sort_keys=True)
        for k, v in sorted((attrs or {}).items()):
            data.attrs[k] = _attr(v)
        if masks:
            mask = f.create_group("mask")
            for name, idx in masks.items():
                mask.create_dataset(name, data=np.array([f"demo_{i}".encode() for i in idx], dtype="S"), **_NO_TIMES)
    return path


def _demo_key(name: str) -> int:
    return int(name.split("_", 1)[1]) if name.startswith("demo_") and name[5:].isdigit() else 10**12


def validate(path: str | os.PathLike) -> dict:
    """Check a file against robomimic's layout; returns a summary or raises DatasetError listing
    every problem found (so a user fixes them all at once)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot be opened as HDF5 ({exc}); the file is truncated, corrupt or not HDF5") from None
    problems: list[str] = []
    summary: dict = {"path": str(path)}
    with f:
        if "data" not in f:
            raise DatasetError(f"{path}: no 'data' group; a robomimic dataset keeps its demos under data/demo_<i>")
        data = f["data"]
        env_args = data.attrs.get("env_args")
        if env_args is None:
            problems.append("data.attrs['env_args'] is missing (JSON with env_name and env_kwargs)")
        else:
            try:
                env_args = json.loads(env_args)
                for key in ("env_name", "env_kwargs"):
                    if key not in env_args:
                        problems.append(f"data.attrs['env_args'] has no {key!r}")
                summary["env_name"] = env_args.get("env_name")
            except (json.JSONDecodeError, TypeError):
                problems.append("data.attrs['env_args'] is not valid JSON")
        demos = sorted((k for k in data.keys() if k.startswith("demo_")), key=_demo_key)
        if not demos:
            problems.append("data has no demo_<i> groups")
        total = 0
        obs_keys = None
        for name in demos:
            g = data[name]
            where = f"data/{name}"
            try:
                n = int(g.attrs["num_samples"]) if "num_samples" in g.attrs else len(g["actions"])
            except Exception as exc:  # noqa: BLE001 - any read error is a problem to report
                problems.append(f"{where}: unreadable ({exc})")
                continue
            if "num_samples" not in g.attrs:
                problems.append(f"{where}: attrs['num_samples'] is missing")
            for key in REQUIRED_DATASETS:
                if key not in g:
                    problems.append(f"{where}/{key} is missing")
                elif g[key].shape[0] != n:
                    problems.append(f"{where}/{key} has {g[key].shape[0]} rows, num_samples is {n}")
            if "obs" not in g:
                problems.append(f"{where}/obs is missing")
            else:
                keys = sorted(g["obs"].keys())
                if obs_keys is None:
                    obs_keys = keys
                elif keys != obs_keys:
                    problems.append(f"{where}/obs has keys {keys}, {demos[0]} has {obs_keys}")
                for key in keys:
                    if g["obs"][key].shape[0] != n:
                        problems.append(f"{where}/obs/{key} has {g['obs'][key].shape[0]} rows, num_samples is {n}")
            for key in ("next_obs",):
                if key in g:
                    for k in g[key].keys():
                        if g[key][k].shape[0] != n:
                            problems.append(f"{where}/{key}/{k} has {g[key][k].shape[0]} rows, num_samples is {n}")
            total += n
        if "total" in data.attrs and int(data.attrs["total"]) != total:
            problems.append(f"data.attrs['total'] is {int(data.attrs['total'])}, the demos hold {total} samples")
        masks = {}
        if "mask" in f:
            for name in f["mask"]:
                members = [m.decode() if isinstance(m, bytes) else str(m) for m in f["mask"][name][()]]
                missing = sorted(set(members) - set(demos), key=_demo_key)
                if missing:
                    problems.append(f"mask/{name} names demos that do not exist: {missing[:5]}")
                masks[name] = len(members)
        summary.update(demos=len(demos), samples=total, obs_keys=obs_keys or [], masks=masks)
    if problems:
        raise DatasetError(f"{path} is not a valid robomimic dataset:\n  - " + "\n  - ".join(problems))
    return summary


def read_env_args(path: str | os.PathLike) -> dict:
    with h5py.File(path, "r") as f:
        return json.loads(f["data"].attrs["env_args"])


def read_episode_attrs(path: str | os.PathLike) -> list[dict]:
    """Each episode's attributes (a rollout's seed, success, first_success_step, ...), in episode
    order, without reading its arrays: what deciding on more rollouts or indexing a bundle needs."""
    with h5py.File(path, "r") as f:
        return [dict(f["data"][name].attrs) for name in sorted(f["data"].keys(), key=_demo_key)]


def read_dataset(path: str | os.PathLike, obs_keys: list[str] | None = None, filter_key: str | None = None,
                 extra_keys: tuple[str, ...] = (), with_next_obs: bool = False) -> list[Episode]:
    """Load episodes (validated first), optionally only some obs keys and one mask filter."""
    summary = validate(path)
    if obs_keys is not None:
        missing = sorted(set(obs_keys) - set(summary["obs_keys"]))
        if missing:
            raise DatasetError(f"{path}: obs keys {missing} are not in the file (it has {summary['obs_keys']})")
    episodes = []
    with h5py.File(path, "r") as f:
        demos = sorted(f["data"].keys(), key=_demo_key)
        if filter_key is not None:
            if "mask" not in f or filter_key not in f["mask"]:
                have = sorted(f["mask"].keys()) if "mask" in f else []
                raise DatasetError(f"{path}: no mask/{filter_key} (filters present: {have})")
            demos = sorted((m.decode() for m in f["mask"][filter_key][()]), key=_demo_key)
        for name in demos:
            g = f["data"][name]
            keys = obs_keys if obs_keys is not None else list(g["obs"].keys())
            episodes.append(Episode(
                obs={k: g["obs"][k][()] for k in keys},
                next_obs={k: g["next_obs"][k][()] for k in keys} if with_next_obs and "next_obs" in g else None,
                actions=g["actions"][()],
                rewards=g["rewards"][()],
                dones=g["dones"][()],
                states=g["states"][()],
                extra={k: g[k][()] for k in extra_keys if k in g},
                attrs={k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()},
            ))
    return episodes
