"""The dataset folder on disk: manifest, per-scene staging files and size-capped shards.

::

    DATASET/manifest.json          scene id -> status (done | staged | failed), shard, sha256, reason
    DATASET/shards/shard-00000.h5  /scenes/<scene_id>/ groups (schemas/dataset/hdf5.v1.json)
    DATASET/staging/<scene_id>.h5  a finished scene waiting for its shard

Crash safety: every file is written under a temporary name and renamed into place
(``os.replace``); the manifest is rewritten the same way after every change and is the only
truth. A finished scene is first staged (its own small file), then packed with its neighbours
into a shard once the scenes before it are resolved and they reach ``shard_mb``; the last shard
stays open and is rewritten when a later run adds scenes. After ``kill -9`` at any moment,
``DatasetStore.open`` removes temporary files, shards the manifest does not list and staged files
of packed scenes; a rerun then redoes only the missing scenes. Shards hold scenes in pipeline
order, so the final layout equals that of an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from goalgrasp_data import __version__
from goalgrasp_data.dataset.record import SCHEMA_VERSION, SceneRecord
from goalgrasp_data.errors import ConfigError, GGDataError

MANIFEST = "manifest.json"
SHARDS = "shards"
STAGING = "staging"
LIBVER = ("earliest", "v110")          # readable by Debian's h5dump too (STACK.md)
ROW_CHUNK = 8192


class DatasetError(GGDataError):
    """A dataset folder or file is unusable (wrong schema version, disk full, corrupt manifest)."""


def atomic_write_bytes(path: Path, data: bytes):
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def check_schema_version(version: str, where: str):
    """Refuse a dataset of another major version, with what to do."""
    try:
        major = int(str(version).split(".")[0])
    except ValueError:
        raise DatasetError(f"{where}: schema_version {version!r} is not semver") from None
    mine = int(SCHEMA_VERSION.split(".")[0])
    if major < mine:
        raise DatasetError(f"{where}: dataset schema {version} is older than this reader's {SCHEMA_VERSION}; "
                           "rebuild it with `gg-data build-dataset` (same pipeline) to migrate")
    if major > mine:
        raise DatasetError(f"{where}: dataset schema {version} is newer than this reader's {SCHEMA_VERSION}; "
                           "upgrade goalgrasp-data to read it")


IMAGES = ("rgb", "depth")
FILTERS = {"gzip": dict(compression="gzip", compression_opts=4, shuffle=True),
           "lzf": dict(compression="lzf", shuffle=True), "none": {}}


def write_scene_group(h5group, rec: SceneRecord, compression: str, image_compression: str = "none"):
    """Write a record into an (empty) h5py group: attrs and chunked, compressed datasets
    (``image_compression`` for rgb and depth, ``compression`` for the rest)."""
    for k, v in rec.attrs.items():
        h5group.attrs[k] = v
    for name, a in sorted(rec.arrays.items()):
        a = np.ascontiguousarray(a)
        comp = FILTERS[image_compression if name in IMAGES else compression]
        kw = {}
        if a.size and a.ndim and comp:
            chunks = (a.shape if a.ndim >= 2 and name in ("rgb", "depth", "instance_mask")
                      else (min(a.shape[0], ROW_CHUNK),) + a.shape[1:])
            kw = dict(comp, chunks=chunks)
        h5group.create_dataset(name, data=a, **kw)


def read_datasets(h5group, names) -> dict[str, np.ndarray]:
    """Read the datasets ``names`` (paths relative to ``h5group``) that exist, through h5py's
    low-level API: a third of the time of ``group[name][()]`` for a scene's many small arrays."""
    import h5py

    out = {}
    gid = h5group.id
    for name in names:
        try:
            d = h5py.h5d.open(gid, name.encode())
        except KeyError:
            continue
        x = np.empty(d.shape, d.dtype)
        if x.size:
            d.read(h5py.h5s.ALL, h5py.h5s.ALL, x)
        out[name] = x
    return out


def read_scene_group(h5group) -> tuple[dict, dict[str, np.ndarray]]:
    """(attrs, {relative path: array}) of a stored scene group."""
    import h5py

    names = []
    h5group.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in h5group.attrs.items()}
    return attrs, read_datasets(h5group, names)


class DatasetStore:
    """Owns one dataset folder while a build runs (one writer process: the build's driver)."""

    def __init__(self, root: Path, manifest: dict, root_attrs: dict, categories: list[tuple[str, str]],
                 shard_bytes: int, compression: str, image_compression: str = "none"):
        self.root = root
        self.m = manifest
        self.root_attrs = root_attrs
        self.categories = categories
        self.shard_bytes = int(shard_bytes)
        self.compression = compression
        self.image_compression = image_compression

    # -- opening -------------------------------------------------------------------------------
    @classmethod
    def open(cls, root: str | Path, identity: dict, root_attrs: dict, categories: list[tuple[str, str]],
             order: list[str], shard_bytes: int, compression: str,
             image_compression: str = "none") -> "DatasetStore":
        """Open (or create) ``root`` for a build with ``identity``; clean up after a crash.
        ``root_attrs`` go on every shard; ``categories`` are (name, shape class) in class-id
        order; ``order`` is the pipeline's scene ids in build order."""
        root = Path(root)
        if root.exists() and not root.is_dir():
            raise ConfigError(f"--out {root}: exists and is not a folder")
        root.mkdir(parents=True, exist_ok=True)
        (root / SHARDS).mkdir(exist_ok=True)
        (root / STAGING).mkdir(exist_ok=True)
        path = root / MANIFEST
        if path.exists():
            try:
                m = json.loads(path.read_text())
            except json.JSONDecodeError as e:
                raise DatasetError(f"{path}: corrupt manifest ({e}); move the folder aside and rebuild") from None
            check_schema_version(m.get("schema_version", "0"), str(path))
            if m.get("identity") != identity or m.get("generator") != f"goalgrasp-data {__version__}":
                diff = _identity_diff(m.get("identity") or {}, identity)
                if m.get("generator") != f"goalgrasp-data {__version__}":
                    diff.append(f"generator {m.get('generator')!r} vs goalgrasp-data {__version__}")
                raise ConfigError(f"--out {root}: holds a dataset built with other settings ({'; '.join(diff)}); "
                                  "use another --out or the same pipeline")
        else:
            m = {"schema_version": SCHEMA_VERSION, "generator": f"goalgrasp-data {__version__}",
                 "identity": identity, "scenes": {}, "shards": []}
        m["order"] = list(order)
        store = cls(root, m, root_attrs, categories, shard_bytes, compression, image_compression)
        store._recover()
        store._save()
        return store

    def _recover(self):
        """Bring the folder in line with the manifest after an interruption."""
        for tmp in list(self.root.rglob(".*.partial-*")):
            tmp.unlink(missing_ok=True)
        listed = {s["name"] for s in self.m["shards"]}
        for f in (self.root / SHARDS).glob("*.h5"):
            if f.name not in listed:                   # renamed into place, manifest not yet updated
                f.unlink()
        for s in list(self.m["shards"]):
            if not (self.root / SHARDS / s["name"]).is_file():
                raise DatasetError(f"{self.root / SHARDS / s['name']}: listed in the manifest but missing; "
                                   "the dataset lost a shard: rebuild into a new folder")
        scenes = self.m["scenes"]
        for f in (self.root / STAGING).glob("*.h5"):
            st = scenes.get(f.stem, {}).get("status")
            if st != "staged":                          # packed already, or never recorded
                f.unlink()
        for sid, e in list(scenes.items()):
            if e["status"] == "staged" and not (self.root / STAGING / f"{sid}.h5").is_file():
                del scenes[sid]

    def _save(self):
        path = self.root / MANIFEST
        try:
            atomic_write_bytes(path, json.dumps(self.m, indent=0, sort_keys=True).encode())
        except OSError as e:
            raise _disk_error(path, e) from None

    # -- queries -------------------------------------------------------------------------------
    def status(self, scene_id: str) -> str | None:
        e = self.m["scenes"].get(scene_id)
        return e["status"] if e else None

    def todo(self) -> list[str]:
        """Scene ids still to build: not done or staged (failed ones are retried)."""
        return [s for s in self.m["order"] if self.status(s) not in ("done", "staged")]

    # -- writing -------------------------------------------------------------------------------
    def _check_space(self, nbytes: int, what: Path):
        free = shutil.disk_usage(self.root).free
        if free < nbytes + (1 << 20):
            raise DatasetError(f"{what}: not enough disk space ({free / 1e6:.1f} MB free, {nbytes / 1e6:.1f} MB "
                               "needed); nothing written is lost: free space and rerun the same command to resume")

    def stage(self, rec: SceneRecord):
        """Write a finished scene to staging/ and record it."""
        import h5py

        path = self.root / STAGING / f"{rec.scene_id}.h5"
        tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
        self._check_space(rec.nbytes, path)
        try:
            digest = rec.content_hash()
            rec.attrs["sha256"] = digest
            with h5py.File(tmp, "w", libver=LIBVER) as f:
                write_scene_group(f.create_group("scenes").create_group(rec.scene_id), rec, self.compression,
                                  self.image_compression)
            os.replace(tmp, path)
        except (OSError, RuntimeError) as e:      # h5py reports some failed writes as RuntimeError
            tmp.unlink(missing_ok=True)
            raise _disk_error(path, e) from None
        self.m["scenes"][rec.scene_id] = {"index": rec.index, "status": "staged", "shard": None,
                                          "sha256": digest, "bytes": path.stat().st_size,
                                          "split": rec.attrs["split"],
                                          "objects": int(len(rec.arrays["objects/object_id"])),
                                          "grasps": int(len(rec.arrays["grasps/width"]))}
        self._save()

    def fail(self, scene_id: str, index: int, reason: str):
        self.m["scenes"][scene_id] = {"index": index, "status": "failed", "shard": None, "reason": reason}
        self._save()

    def _packable(self) -> list[str]:
        """Staged scenes whose predecessors (in build order) are all resolved, in order."""
        out = []
        for sid in self.m["order"]:
            st = self.status(sid)
            if st is None:
                break
            if st == "staged":
                out.append(sid)
        return out

    def pack(self, final: bool = False):
        """Move packable staged scenes into shards: closed shards of ``shard_bytes``; with
        ``final`` the remainder goes into the open last shard."""
        ready = self._packable()
        while ready:
            shards = self.m["shards"]
            open_shard = shards[-1] if shards and not shards[-1]["closed"] else None
            have = open_shard["bytes"] if open_shard else 0
            take, total = [], have
            for sid in ready:
                take.append(sid)
                total += self.m["scenes"][sid]["bytes"]
                if total >= self.shard_bytes:
                    break
            closes = total >= self.shard_bytes
            if not closes and not final:
                return
            self._write_shard(open_shard, take, total, closes)
            ready = ready[len(take):]

    def _write_shard(self, open_shard: dict | None, take: list[str], total: int, closes: bool):
        import h5py

        from goalgrasp_data.provenance import git_commit

        name = open_shard["name"] if open_shard else f"shard-{len(self.m['shards']):05d}.h5"
        path = self.root / SHARDS / name
        tmp = path.with_name(f".{name}.partial-{os.getpid()}")
        self._check_space(total, path)
        try:
            with h5py.File(tmp, "w", libver=LIBVER) as dst:
                for k, v in self.root_attrs.items():
                    dst.attrs[k] = v
                dst.attrs["git_commit"] = git_commit()
                cats = self.categories
                dst["categories/name"] = np.array([c.encode() for c, _ in cats], "S32")
                dst["categories/shape_class"] = np.array([s.encode() for _, s in cats], "S16")
                sg = dst.create_group("scenes")
                if open_shard:
                    with h5py.File(path, "r") as old:
                        for sid in open_shard["scenes"]:
                            old.copy(old["scenes"][sid], sg, name=sid)
                for sid in take:
                    with h5py.File(self.root / STAGING / f"{sid}.h5", "r") as src:
                        src.copy(src["scenes"][sid], sg, name=sid)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except (OSError, RuntimeError) as e:      # h5py reports some failed writes as RuntimeError
            tmp.unlink(missing_ok=True)
            raise _disk_error(path, e) from None
        entry = {"name": name, "scenes": (open_shard["scenes"] if open_shard else []) + take,
                 "bytes": int(total), "closed": bool(closes)}
        if open_shard:
            self.m["shards"][-1] = entry
        else:
            self.m["shards"].append(entry)
        for sid in take:
            self.m["scenes"][sid].update(status="done", shard=f"{SHARDS}/{name}")
        self._save()
        for sid in take:
            (self.root / STAGING / f"{sid}.h5").unlink(missing_ok=True)


def _disk_error(path: Path, e: OSError) -> DatasetError:
    import errno

    full = getattr(e, "errno", None) in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT) or \
        any(w in str(e).lower() for w in ("no space", "file too large", "quota", "errno = 28", "errno = 27"))
    what = "disk full (or file size limit reached)" if full else f"write failed ({e})"
    return DatasetError(f"{path}: {what}; the scenes already written are safe: free space and rerun the "
                        "same command to resume")


def _identity_diff(old: dict, new: dict) -> list[str]:
    out = []
    oc, nc = old.get("config", {}), new.get("config", {})
    for k in sorted(set(oc) | set(nc)):
        if oc.get(k) != nc.get(k):
            out.append(f"{k}: {oc.get(k)!r} vs {nc.get(k)!r}")
    of, nf = old.get("files", {}), new.get("files", {})
    for k in sorted(set(of) | set(nf)):
        if of.get(k) != nf.get(k):
            out.append(f"{k} file changed")
    return out or ["identity differs"]
