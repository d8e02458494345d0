"""Rollout bundles: a cell's policies and every rollout its detection protocol scores, in one file.

A method author with a bundle scores a detector without a simulator, on the very rollouts the
bundle's maker scored (a retrained policy on another CPU would differ in its last digits, and its
rollouts with it). One HDF5 file per (task, modality) cell, `<task>-<modality>.fgbundle.h5`:

    attrs    fgbench_bundle (BUNDLE_VERSION), manifest (JSON), manifest_sha256
    members/<i>                    uint8, gzip: the bytes of one cache entry (a policy checkpoint, or
                                   a robomimic-layout rollout file: data/demo_<i>/obs, features, ...)
    rollouts/policy_<p>/<key>/     per rollout of that file: seed, success, first_success_step,
                                   disturbance_start, length (readable without unpacking)

The manifest names every member (its cache path, sha256, size, the split or condition it holds,
its cache record), the profile the rollouts were collected under, the policies' identities
(fgbench.pipeline.policy_identity), fgbench's and the packages' versions, CPU and git commit. Its
sha256 is the bundle's name: the leaderboard cites it.

`import_bundles` verifies everything before it writes anything: a truncated, altered or
incompatible file is refused with one line and the cache is left as it was. The members go where
the pipeline looks for them (the same cache keys), and the policies are registered by identity, so
`ensure_policy` takes a bundled checkpoint instead of training one (unless FGBENCH_RETRAIN=1).
With FGBENCH_NO_SIM=1 (`fgbench run --bundle`) a rollout that is not cached is an error, not a
simulation.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fgbench import cache
from fgbench.errors import FgbenchError

BUNDLE_VERSION = 1
SUFFIX = ".fgbundle.h5"
REGISTRY = "bundles"  # cache stage holding one JSON per imported bundle
NO_SIM = "FGBENCH_NO_SIM"
RETRAIN = "FGBENCH_RETRAIN"


class BundleError(FgbenchError):
    """A bundle that cannot be used; the message says what is wrong and what to do."""


def no_simulator() -> bool:
    return os.environ.get(NO_SIM, "") not in ("", "0")


def retrain_asked() -> bool:
    return os.environ.get(RETRAIN, "") not in ("", "0")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# -- export ---------------------------------------------------------------------------------------
def export_bundles(profile, cells: list[tuple[str, str]], out: str | Path, workers: int | None = None,
                   log=print) -> list[Path]:
    """Write one bundle per cell of `profile` into the folder `out`: its policies (every policy
    seed) and their train, calib and test rollouts, collected or trained first where not cached."""
    from fgbench.protocols.common import collect_plan, policy_for

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for task, modality in cells:
        members, index = [], {}
        for policy_seed in range(profile.policy_seeds):
            policy = policy_for(task, modality, profile, workers, policy_seed)
            configs, paths, _, skipped = collect_plan(policy, task, modality, profile, workers)
            members.append(_member(policy, "policy", policy_seed, "policy", skipped=skipped,
                                   identity=_identity_for(task, modality, profile, policy_seed)))
            for key, config in configs.items():
                path = paths[key]
                members.append(_member(path, "rollouts", policy_seed, key, config=asdict(config)))
                index[(policy_seed, key)] = path
        path = out / f"{task}-{modality}{SUFFIX}"
        _write(path, _manifest(profile, task, modality, members), index)
        log(f"bundle {task}/{modality}: {path} ({path.stat().st_size / 1e6:.1f} MB, "
            f"manifest {bundle_id(path)[:16]})")
        written.append(path)
    return written


def _identity_for(task: str, modality: str, profile, policy_seed: int) -> str:
    from fgbench.pipeline import policy_identity
    from fgbench.protocols.common import policy_overrides

    return policy_identity(task, modality, n_demos=profile.demos, **policy_overrides(profile, modality, policy_seed))


def _member(path: Path, role: str, policy_seed: int, key: str, **more) -> dict:
    path = Path(path)
    try:
        name = path.resolve().relative_to(cache.cache_root().resolve()).as_posix()
    except ValueError:  # a checkpoint shipped outside the cache goes into its policies stage
        name = f"policies/{path.name}"
    return {"name": name, "role": role, "policy_seed": policy_seed,
            "key": key, "sha256": cache.sha256(path), "bytes": path.stat().st_size,
            "record": cache.read_meta(path).get("measured", {}), **more, "_path": str(path)}


def _manifest(profile, task: str, modality: str, members: list[dict]) -> dict:
    from fgbench import __version__
    from fgbench.provenance import cpu, git_commit, versions

    profile_fields = {k: v for k, v in asdict(profile).items() if k != "source"}
    return {"bundle_version": BUNDLE_VERSION, "fgbench": __version__, "task": task, "modality": modality,
            "profile": profile_fields, "packages": versions(), "cpu": cpu(), "git_commit": git_commit(),
            "members": [{k: v for k, v in m.items() if k != "_path"} for m in members],
            "_paths": [m["_path"] for m in members]}


def _write(path: Path, manifest: dict, index: dict) -> None:
    import h5py

    paths = manifest.pop("_paths")
    text = json.dumps(manifest, sort_keys=True, default=str)
    with cache.atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["fgbench_bundle"] = BUNDLE_VERSION
        f.attrs["manifest"] = text
        f.attrs["manifest_sha256"] = _sha256(text.encode())
        group = f.create_group("members")
        for i, member_path in enumerate(paths):
            data = np.frombuffer(Path(member_path).read_bytes(), dtype=np.uint8)
            group.create_dataset(str(i), data=data, compression="gzip", compression_opts=4, shuffle=False,
                                 chunks=(min(len(data), 1 << 20),) if len(data) else None)
        for (policy_seed, key), rollout_path in index.items():
            _write_index(f.require_group(f"rollouts/policy_{policy_seed}/{key}"), rollout_path)


def _write_index(group, rollout_path: Path) -> None:
    """Per-rollout outcomes of a rollout file, as arrays a reader sees without unpacking it."""
    from fgbench.hdf5io import read_episode_attrs

    rows = read_episode_attrs(rollout_path)
    for name in ("seed", "success", "first_success_step", "disturbance_start"):
        group.create_dataset(name, data=np.array([r.get(name, -1) for r in rows]))
    group.create_dataset("length", data=np.array([int(r["num_samples"]) for r in rows]))


def bundle_id(path: str | Path) -> str:
    """A bundle file's name for citations: the sha256 of its manifest (which hashes every member)."""
    import h5py

    with h5py.File(path, "r") as f:
        return str(f.attrs["manifest_sha256"])


# -- import ---------------------------------------------------------------------------------------
@dataclass
class Verified:
    path: Path
    manifest: dict
    manifest_sha256: str
    contents: list[bytes]  # the members' bytes, in manifest order


def bundle_files(source: str | Path) -> list[Path]:
    source = Path(source)
    if source.is_dir():
        files = sorted(source.glob(f"*{SUFFIX}"))
        if not files:
            raise BundleError(f"{source}: no bundle files (*{SUFFIX}) in this folder; give the folder "
                              "`fgbench bundle export` wrote, or one of its files")
        return files
    if not source.is_file():
        raise BundleError(f"{source}: no such bundle file or folder")
    return [source]


def verify(path: str | Path) -> Verified:
    """Read and check one bundle file completely; raise BundleError (one line) at the first problem."""
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            if "fgbench_bundle" not in f.attrs:
                raise BundleError(f"{path}: not an fgbench bundle (no fgbench_bundle attribute); "
                                  "make one with `fgbench bundle export`")
            version = int(f.attrs["fgbench_bundle"])
            if version != BUNDLE_VERSION:
                raise BundleError(f"{path}: bundle version {version}, but this fgbench reads version "
                                  f"{BUNDLE_VERSION}; use the fgbench release that made it, or ask for a re-export")
            text = str(f.attrs["manifest"])
            stated = str(f.attrs["manifest_sha256"])
            if _sha256(text.encode()) != stated:
                raise BundleError(f"{path}: its manifest does not match its hash (the file was altered); "
                                  "download the bundle again")
            manifest = json.loads(text)
            contents = []
            for i, member in enumerate(manifest["members"]):
                if str(i) not in f.get("members", {}):
                    raise BundleError(f"{path}: member {member['name']} is missing (the file is incomplete); "
                                      "download the bundle again")
                data = f["members"][str(i)][()].tobytes()
                if len(data) != member["bytes"] or _sha256(data) != member["sha256"]:
                    raise BundleError(f"{path}: member {member['name']} does not match its sha256 (the file "
                                      "was altered or damaged); download the bundle again")
                contents.append(data)
    except BundleError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BundleError(f"{path}: cannot be read as a bundle ({first}): the file is truncated or damaged; "
                          "download it again") from None
    return Verified(path, manifest, stated, contents)


def import_bundles(source: str | Path, log=print) -> list[dict]:
    """Verify every bundle file of `source` (a file or the folder export wrote), then place their
    members in the cache and register their policies. Nothing is written unless all verify."""
    verified = [verify(p) for p in bundle_files(source)]
    for v in verified:
        _check_keys(v)
    records = []
    for v in verified:
        for member, data in zip(v.manifest["members"], v.contents):
            _place(member, data)
        record = {"bundle": v.manifest_sha256, "file": v.path.name, "task": v.manifest["task"],
                  "modality": v.manifest["modality"], "profile": v.manifest["profile"],
                  "policies": [{"identity": m["identity"], "policy_seed": m["policy_seed"],
                                "path": m["name"], "sha256": m["sha256"]}
                               for m in v.manifest["members"] if m["role"] == "policy"]}
        registry = cache.cache_root() / REGISTRY / f"{v.manifest_sha256[:16]}.json"
        with cache.atomic_path(registry) as tmp:
            tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
        log(f"bundle {v.manifest['task']}/{v.manifest['modality']} ({v.manifest_sha256[:16]}): "
            f"{len(v.contents)} files verified and in the cache")
        records.append(record)
    return records


def _check_keys(v: Verified) -> None:
    """Every rollout member must sit where this fgbench's pipeline would look for it: the same
    cache key from its collection config and its policy's bytes (else the keys changed between
    fgbench versions, and `run` would not find it)."""
    from fgbench.rollout import CollectConfig, rollout_key

    policies = {m["policy_seed"]: m for m in v.manifest["members"] if m["role"] == "policy"}
    for member in v.manifest["members"]:
        if member["role"] != "rollouts":
            continue
        config = CollectConfig(**member["config"])
        policy = policies[member["policy_seed"]]
        expected = rollout_key(config, policy["sha256"][:16]).relative_to(cache.cache_root()).as_posix()
        if expected != member["name"]:
            raise BundleError(f"{v.path}: made by an fgbench whose cache keys differ from this one's "
                              f"({member['name']} would be {expected} here); use the fgbench release that made "
                              "it (manifest git_commit " + str(v.manifest.get("git_commit")) + ")")


def _place(member: dict, data: bytes) -> None:
    dest = cache.cache_root() / member["name"]
    if dest.is_file() and cache.check(dest) is None and cache.sha256(dest) == member["sha256"]:
        return
    with cache.lock(dest):
        def make(tmp: Path) -> dict:
            tmp.write_bytes(data)
            return dict(member.get("record", {}))

        cache.publish(dest, make)


# -- what imported bundles provide ----------------------------------------------------------------
def _registered() -> list[dict]:
    folder = cache.cache_root() / REGISTRY
    out = []
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else ():
        try:
            out.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            continue
    return out


# The checkpoints shipped with fgbench (`fgbench bundle ship`): the repository's policies/ folder
SHIPPED = Path(__file__).resolve().parent.parent / "policies"
SHIPPED_INDEX = "index.json"


def _shipped() -> list[dict]:
    try:
        return json.loads((SHIPPED / SHIPPED_INDEX).read_text())["policies"]
    except (OSError, ValueError, KeyError):
        return []


def bundled_policy(identity: str) -> Path | None:
    """A checkpoint that stands in for training the policy `identity` names: one an imported bundle
    registered, else one shipped in the repository's policies/ folder; only if its bytes are intact."""
    candidates = [(cache.cache_root() / p["path"], p["sha256"]) for record in _registered() for p in record["policies"]
                  if p["identity"] == identity]
    candidates += [(SHIPPED / p["file"], p["sha256"]) for p in _shipped() if p["identity"] == identity]
    for path, digest in candidates:
        if path.is_file() and cache.file_hash(path) == digest[:16]:
            return path
    return None


def ship_policies(profile, cells: list[tuple[str, str]], out: Path = SHIPPED, workers: int | None = None,
                  log=print) -> Path:
    """Copy the profile's policy checkpoints of `cells` (trained first where not cached) into `out`
    with an index of their identities: committed there, they spare a fresh clone demos and training."""
    import shutil

    from fgbench.protocols.common import policy_for

    out.mkdir(parents=True, exist_ok=True)
    index_path = out / SHIPPED_INDEX
    try:
        entries = {p["file"]: p for p in json.loads(index_path.read_text())["policies"]}
    except (OSError, ValueError, KeyError):
        entries = {}
    for task, modality in cells:
        for policy_seed in range(profile.policy_seeds):
            policy = Path(policy_for(task, modality, profile, workers, policy_seed))
            name = f"{task}-{modality}-{profile.name}-p{policy_seed}.pt"
            if policy.resolve() != (out / name).resolve():  # shipping again finds the shipped file itself
                shutil.copyfile(policy, out / name)
            entries[name] = {"file": name, "task": task, "modality": modality, "profile": profile.name,
                             "policy_seed": policy_seed, "sha256": cache.sha256(policy),
                             "identity": _identity_for(task, modality, profile, policy_seed)}
            log(f"shipped {task}/{modality} policy {policy_seed}: {out / name} ({policy.stat().st_size / 1e6:.1f} MB)")
    with cache.atomic_path(index_path) as tmp:
        tmp.write_text(json.dumps({"policies": sorted(entries.values(), key=lambda p: p["file"])}, indent=1,
                                  sort_keys=True) + "\n")
    return index_path


def bundle_of(policy_path: str | Path) -> str:
    """The manifest sha256 of the imported bundle that holds this policy checkpoint ("" if none)."""
    digest = cache.file_hash(policy_path)
    for record in _registered():
        if any(p["sha256"][:16] == digest for p in record["policies"]):
            return record["bundle"]
    return ""


def bundle_profile(source: str | Path):
    """The Profile a bundle's rollouts were collected under (the same for every file of a folder)."""
    from fgbench.profile import Profile

    import h5py

    profiles, sims = {}, set()
    for path in bundle_files(source):
        try:
            with h5py.File(path, "r") as f:
                manifest = json.loads(str(f.attrs["manifest"]))
        except (OSError, KeyError, ValueError) as exc:
            raise BundleError(f"{path}: cannot be read as a bundle ({exc}); download it again") from None
        profiles[json.dumps(manifest["profile"], sort_keys=True)] = manifest["profile"]
        sims |= {m["config"]["sim"] for m in manifest["members"] if m["role"] == "rollouts"}
    if len(profiles) != 1:
        raise BundleError(f"{source}: its files were made under {len(profiles)} different profiles; "
                          "run them as separate folders")
    fields = dict(next(iter(profiles.values())))
    if len(sims) == 1:  # the control-step path the rollouts were collected on: their cache keys hold it
        fields["sim"] = sims.pop()
    return Profile.parse({k: v for k, v in fields.items() if v is not None}, source=f"bundle {Path(source).name}")


def cells_of(source: str | Path) -> list[tuple[str, str]]:
    import h5py

    cells = []
    for path in bundle_files(source):
        with h5py.File(path, "r") as f:
            manifest = json.loads(str(f.attrs["manifest"]))
        cells.append((manifest["task"], manifest["modality"]))
    return cells

