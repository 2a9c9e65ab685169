"""The dataset folder on disk: manifest, per-scene staging files and size-capped shards.

::

    DATASET/manifest.json          scene id -> status (done | staged | failed), shard, sha256, reason
    DATASET/shards/shard-00000.h5  /scenes/<scene_id>/ groups (schemas/dataset/hdf5.v1.json) and
                                   /shard_record: this shard's manifest entries (its own truth)
    DATASET/staging/<scene_id>.h5  a finished scene waiting for its shard
    DATASET/.lock                  flock'ed by the one process writing the folder (pid, host)
    DATASET/damaged/               damaged files moved aside by a build (never deleted)

One writer: ``DatasetStore.open`` takes an exclusive ``fcntl.flock`` on ``DATASET/.lock`` and
refuses, naming the holder, while another process holds it. The kernel releases the lock when
its holder dies (even by ``kill -9``), so a stale lock file is taken over; its text (pid, host,
command) is informational.

Crash safety: every file is written under a temporary name and renamed into place
(``os.replace``); the manifest is rewritten the same way after every change. A finished scene is
first staged (its own small file), then packed with its neighbours into a shard once the scenes
before it are resolved and they reach ``shard_mb``; the last shard stays open and is rewritten
when a later run adds scenes. Shards are the truth: each carries the manifest entries of its
scenes, so ``DatasetStore.open`` rebuilds a missing, corrupt or stale manifest from the shards
and staged files (a shard renamed into place before its manifest update is adopted). Every scene
of every shard is checked against its hash on open; a shard that is missing, unreadable or holds a
damaged scene is repaired: its good scenes (and those of the later shards) go back to staging,
damaged files are moved to ``damaged/``, and the rerun rebuilds exactly the damaged scenes. A
shard of other settings, or one it cannot account for, makes ``open`` refuse; it deletes no shard
whose every scene is not safely elsewhere. Shards hold scenes in pipeline order, so the final
layout equals that of an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from pathlib import Path

import numpy as np

from goalgrasp_data import __version__
from goalgrasp_data.dataset.record import SCHEMA_VERSION, SceneRecord, content_hash, hashes_attrs
from goalgrasp_data.errors import ConfigError, GGDataError

MANIFEST = "manifest.json"
SHARDS = "shards"
STAGING = "staging"
DAMAGED = "damaged"
LOCK = ".lock"
SHARD_RECORD = "shard_record"
SHARD_NAME = re.compile(r"^shard-(\d{5})\.h5$")
LIBVER = ("earliest", "v110")          # readable by Debian's h5dump too (STACK.md)
ROW_CHUNK = 8192
#: what a scene id may be: one path component (it names a staged file, an HDF5 group and an
#: export folder, ``<id>.h5`` within a file system's 255 bytes) of 1 to 200 bytes of UTF-8 text,
#: with no ``/``, ``\\`` or control character, not starting with ``.`` (so never ``.`` or ``..``);
#: spaces and other scripts are fine
SCENE_ID = re.compile(r"[^./\\\x00-\x1f\x7f][^/\\\x00-\x1f\x7f]*")
SCENE_ID_BYTES = 200
SCENE_ID_RULE = ("one path component of 1 to 200 bytes: UTF-8 text without '/', '\\' or control characters, "
                 "not starting with '.'")
STATUSES = ("done", "staged", "failed")
SHARD_PATH = re.compile(r"^shards/shard-\d{5}\.h5$")


class DatasetError(GGDataError):
    """A dataset folder or file is unusable (wrong schema version, disk full, corrupt manifest)."""


def is_scene_id(sid) -> bool:
    """Whether ``sid`` is a usable scene id (``SCENE_ID``)."""
    if not isinstance(sid, str) or SCENE_ID.fullmatch(sid) is None:
        return False
    try:
        n = len(sid.encode("utf-8"))               # a lone surrogate: bytes of a name that is not UTF-8
    except UnicodeEncodeError:
        return False
    return n <= SCENE_ID_BYTES


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def parse_json(text: str):
    """``json.loads`` that refuses NaN and Infinity (not JSON; we never write them)."""
    return json.loads(text, parse_constant=_no_constant)


def dump_json(data, **kw) -> str:
    """``json.dumps`` that refuses NaN and Infinity (``ValueError``) instead of writing them."""
    return json.dumps(data, allow_nan=False, **kw)


def _is_int(x, low: int = 0) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= low


def _scene_entry_problems(sid, e) -> list[str]:
    where = f"scenes[{sid!r}]"
    if not is_scene_id(sid):
        return [f"{where}: {sid!r} is not a scene id ({SCENE_ID_RULE})"]
    if not isinstance(e, dict):
        return [f"{where}: {type(e).__name__} where an object is expected"]
    out = []
    st = e.get("status")
    if st not in STATUSES:
        out.append(f"{where}.status: {st!r} is not one of {list(STATUSES)}")
    if not _is_int(e.get("index")):
        out.append(f"{where}.index: {e.get('index')!r} is not a whole number >= 0")
    if st == "done" and not (isinstance(e.get("shard"), str) and SHARD_PATH.match(e["shard"])):
        out.append(f"{where}.shard: {e.get('shard')!r} is not shards/shard-NNNNN.h5")
    if st in ("done", "staged") and not isinstance(e.get("sha256"), str):
        out.append(f"{where}.sha256: missing")
    for k in ("bytes", "objects", "grasps"):
        if k in e and not _is_int(e[k]):
            out.append(f"{where}.{k}: {e[k]!r} is not a whole number >= 0")
    for k in ("split", "reason"):
        if k in e and not isinstance(e[k], str):
            out.append(f"{where}.{k}: {e[k]!r} is not text")
    return out


def _shard_entry_problems(i, s) -> list[str]:
    where = f"shards[{i}]"
    if not isinstance(s, dict):
        return [f"{where}: {type(s).__name__} where an object is expected"]
    out = []
    if not (isinstance(s.get("name"), str) and SHARD_NAME.match(s["name"])):
        out.append(f"{where}.name: {s.get('name')!r} is not shard-NNNNN.h5")
    sc = s.get("scenes")
    if not isinstance(sc, list) or not all(is_scene_id(x) for x in sc):
        out.append(f"{where}.scenes: not a list of scene ids ({SCENE_ID_RULE})")
    if not _is_int(s.get("bytes")):
        out.append(f"{where}.bytes: {s.get('bytes')!r} is not a whole number >= 0")
    if not isinstance(s.get("closed"), bool):
        out.append(f"{where}.closed: {s.get('closed')!r} is not true or false")
    return out


def manifest_problems(m) -> list[str]:
    """What makes ``m`` (a parsed ``manifest.json``) unusable to the readers and the build: the
    structure every one of them relies on (types, statuses, scene ids, shard names), at most 10
    problems. [] = usable (``validate`` checks it against the full schema too)."""
    if not isinstance(m, dict):
        return [f"{type(m).__name__} where an object is expected"]
    out = []
    for k in ("schema_version", "generator"):
        if not isinstance(m.get(k), str):
            out.append(f"{k}: missing or not text")
    ident = m.get("identity")
    if not isinstance(ident, dict) or not isinstance(ident.get("config"), dict) or \
            not isinstance(ident.get("files"), dict):
        out.append("identity: missing, or not an object of config and files")
    sc, sh = m.get("scenes"), m.get("shards")
    if not isinstance(sc, dict):
        out.append("scenes: missing or not an object")
    else:
        for sid, e in sc.items():
            out += _scene_entry_problems(sid, e)
            if len(out) >= 10:
                return out[:10]
    if not isinstance(sh, list):
        out.append("shards: missing or not a list")
    else:
        for i, s in enumerate(sh):
            out += _shard_entry_problems(i, s)
    if "order" in m and (not isinstance(m["order"], list) or not all(is_scene_id(x) for x in m["order"])):
        out.append(f"order: not a list of scene ids ({SCENE_ID_RULE})")
    return out[:10]


def shard_record_problems(rec, name: str) -> list[str]:
    """What makes a shard's own record (``/shard_record``) unusable: its shard entry (named
    ``name``) and a manifest entry of status ``done`` for each of its scenes."""
    if not isinstance(rec, dict) or not isinstance(rec.get("scenes"), dict):
        return ["not an object of shard and scenes"]
    out = _shard_entry_problems(0, rec.get("shard"))
    if out:
        return out
    if rec["shard"]["name"] != name:
        return [f"names shard {rec['shard']['name']!r}"]
    for sid in rec["shard"]["scenes"]:
        out += _scene_entry_problems(sid, rec["scenes"].get(sid))
    return out[:10]


def root_hash(attrs: dict, categories: list[tuple[str, str]]) -> str:
    """sha256 of a shard's root attributes (``record.canonical_attrs``) and its categories (name,
    shape class), kept in its shard record as ``root_sha256``: the readers pass over a shard whose
    root attributes changed (layout 1.3 shards written before it have none)."""
    import hashlib

    from goalgrasp_data.dataset.record import canonical_attrs

    h = hashlib.sha256(canonical_attrs(attrs))
    h.update(b"|" + json.dumps([[str(n), str(c)] for n, c in categories]).encode())
    return h.hexdigest()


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


#: a dataset of at most this many bytes is stored contiguous and unfiltered: a chunked dataset
#: carries a chunk index of its own, about 2 KB each, more than such an array compresses by (a
#: scene holds about 40 of them: 0.08 MB of a 1.4 MB scene, measured in benchmarks/bench_dataset.py)
SMALL_BYTES = 16 << 10


def write_scene_group(h5group, rec: SceneRecord, compression: str, image_compression: str = "none"):
    """Write a record into an (empty) h5py group: attrs and datasets, the large ones chunked and
    compressed (``image_compression`` for rgb and depth, one chunk per image, ``compression`` for
    the rest), those of at most ``SMALL_BYTES`` contiguous. Every filter is lossless: the arrays
    read back bit for bit (their crc32 and the scene hash are of the arrays written)."""
    for k, v in rec.attrs.items():
        h5group.attrs[k] = v
    for name, a in sorted(rec.arrays.items()):
        a = np.ascontiguousarray(a)
        comp = FILTERS[image_compression if name in IMAGES else compression]
        kw = {}
        if a.size and a.ndim and comp and a.nbytes > SMALL_BYTES:
            chunks = (a.shape if a.ndim >= 2 and name in ("rgb", "depth", "instance_mask")
                      else (min(a.shape[0], ROW_CHUNK),) + a.shape[1:])
            kw = dict(comp, chunks=chunks)
        h5group.create_dataset(name, data=a, **kw).attrs[CRC_ATTR] = np.uint32(array_crc32(a))


CRC_ATTR = "crc32"


def array_crc32(a: np.ndarray) -> int:
    """zlib.crc32 of an array's bytes (C order): the cheap per-dataset check the loaders use."""
    import zlib

    a = np.ascontiguousarray(a)
    return zlib.crc32(a.data) if a.size else 0


class ChecksumMismatch(ValueError):
    """A dataset's bytes do not match its stored crc32 (``names`` lists them)."""

    def __init__(self, names: list[str]):
        self.names = names
        super().__init__(f"crc32 of {', '.join(names)} does not match the one recorded at build time")


def read_datasets(h5group, names, check: bool = False) -> dict[str, np.ndarray] | None:
    """Read the datasets ``names`` (paths relative to ``h5group``) that exist, through h5py's
    low-level API: a third of the time of ``group[name][()]`` for a scene's many small arrays.
    With ``check``, each array's crc32 is compared with its ``crc32`` attribute (layout >= 1.1):
    ``ChecksumMismatch`` on a difference; None when a dataset has no such attribute (older
    layouts: the caller checks the scene hash instead)."""
    import h5py

    out = {}
    bad = []
    gid = h5group.id
    for name in names:
        try:
            d = h5py.h5d.open(gid, name.encode())
        except KeyError:
            continue
        x = _alloc(d, name)
        if x.size:
            d.read(h5py.h5s.ALL, h5py.h5s.ALL, x)
        if check:
            if not h5py.h5a.exists(d, CRC_ATTR.encode()):
                return None
            want = np.empty((), np.uint32)
            h5py.h5a.open(d, CRC_ATTR.encode()).read(want)
            if array_crc32(x) != int(want):
                bad.append(name)
        out[name] = x
    if bad:
        raise ChecksumMismatch(bad)
    return out


#: a stored dataset is read only when its shape holds at most this many times the bytes it takes
#: in the file (plus ``READ_SLACK``): a damaged shape would otherwise allocate (and fill) terabytes
READ_RATIO = 256
READ_SLACK = 64 << 20


def _alloc(d, name: str) -> np.ndarray:
    """An empty array for h5py dataset id ``d``, refused (``ValueError``) when its shape claims far
    more bytes than the file holds for it (a damaged dataspace)."""
    n = d.dtype.itemsize
    for k in d.shape:
        n *= k
    if n > READ_SLACK and n > READ_RATIO * d.get_storage_size() + READ_SLACK:
        raise ValueError(f"{name}: shape {d.shape} claims {n} bytes, the file holds {d.get_storage_size()}")
    return np.empty(d.shape, d.dtype)


def layout_problems(names) -> list[str]:
    """Dataset paths of a scene that break the layout spec: required ones missing, unknown ones
    present (a damaged name)."""
    from goalgrasp_data.dataset.record import layout_spec

    spec = layout_spec()["datasets"]
    names = set(names)
    out = [f"{n}: missing" for n in spec if n not in names and not spec[n].get("optional")]
    out += [f"{n}: not a dataset of the layout" for n in sorted(names - set(spec))]
    return out


def read_scene_group(h5group) -> tuple[dict, dict[str, np.ndarray]]:
    """(attrs, {relative path: array}) of a stored scene group."""
    import h5py

    foreign = []                    # a link or storage that makes h5py read another file is refused

    def _link(name, link):
        if not isinstance(link, h5py.HardLink):
            foreign.append(f"{name}: a {type(link).__name__}")

    try:
        h5group.visititems_links(_link)
    except SystemError as e:        # h5py re-raises a damaged link's RuntimeError from its lock as SystemError
        raise RuntimeError(f"links unreadable ({e.__cause__ or e})") from None
    names = []
    h5group.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    for n in names:
        d = h5group[n]
        if d.external is not None or d.is_virtual:
            foreign.append(f"{n}: stores its data {'in other files' if d.external else 'as a virtual dataset'}")
    if foreign:
        raise ValueError(f"holds what is not in the shard ({'; '.join(foreign[:3])}); a dataset we built never "
                         f"does, so it is not read")
    attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in h5group.attrs.items()}
    return attrs, read_datasets(h5group, names)


#: what h5py raises for a truncated, damaged or inconsistent file
READ_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError)
REBUILD_HINT = "rerun the same `gg-data build-dataset` command (same --pipeline and --out) to rebuild it"


def scene_hash(attrs: dict, arrays: dict, schema_version: str) -> str:
    """The content hash of a stored scene under the definition of its layout version."""
    return content_hash(arrays, attrs if hashes_attrs(schema_version) else None)


def verified_scene(h5group, expected: str | None, schema_version: str, where: str) -> tuple[dict, dict]:
    """Read a scene group and check it against its hash (the ``sha256`` attribute and
    ``expected``, the manifest's, when given). Raises ``DatasetError`` naming ``where`` (the
    shard file and scene) when it cannot be read or its content changed since the build."""
    try:
        attrs, arrays = read_scene_group(h5group)
        h = scene_hash(attrs, arrays, schema_version)
    except READ_ERRORS as e:
        raise DatasetError(f"{where}: unreadable ({type(e).__name__}: {e}); {REBUILD_HINT}") from None
    if attrs.get("sha256") != h or (expected is not None and expected != h):
        raise DatasetError(f"{where}: content hash does not match the one recorded at build time (data or "
                           f"attributes changed on disk); {REBUILD_HINT}")
    bad = layout_problems(arrays)
    if bad:
        raise DatasetError(f"{where}: damaged ({'; '.join(bad[:3])}); {REBUILD_HINT}")
    return attrs, arrays


def read_shard_record(path: Path) -> dict:
    """The root attributes that identify a shard (schema_version, generator, identity) and its
    record (``{"shard": manifest shard entry, "scenes": {scene id: manifest entry}}``; None in
    layout 1.0 shards). Raises ``DatasetError`` when the file cannot be opened."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            out = {k: (f.attrs[k].item() if isinstance(f.attrs[k], np.generic) else f.attrs[k])
                   for k in ("schema_version", "generator", "identity") if k in f.attrs}
            out["record"] = None
            if SHARD_RECORD in f:
                out["record"] = parse_json(bytes(f[SHARD_RECORD][()]).decode())
            out["groups"] = sorted(f["scenes"].keys()) if "scenes" in f else []
    except READ_ERRORS as e:
        raise DatasetError(f"{path}: cannot open the shard ({type(e).__name__}: {e})") from None
    return out


def _holder(fd: int) -> str:
    try:
        d = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        d = {}
    if not d:
        return "another process"
    return f"pid {d.get('pid')} on {d.get('host')} ({d.get('command')}, since {d.get('since')})"


class DatasetLock:
    """Exclusive ``fcntl.flock`` on ``<folder>/.lock``: one writer per dataset folder. The file
    holds the holder's pid, host, command and start time as JSON; it is emptied on release. The
    kernel drops the lock when its holder dies, so a file left by a killed process is taken over
    (``previous`` is the text it held)."""

    def __init__(self, folder: str | Path, command: str):
        self.folder = Path(folder)
        self.command = command
        self.fd: int | None = None
        self.previous = ""

    def acquire(self) -> "DatasetLock":
        import fcntl
        import socket

        path = self.folder / LOCK
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise DatasetError(f"{path}: cannot create the lock file ({e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise DatasetError(f"{self.folder}: is being written by {holder}; one writer per dataset folder: "
                               "wait for it to finish (or stop it), then rerun") from None
        except OSError as e:
            os.close(fd)
            raise DatasetError(f"{path}: cannot lock ({e})") from None
        self.previous = _holder(fd) if os.fstat(fd).st_size else ""
        text = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                           "since": time.strftime("%Y-%m-%dT%H:%M:%S")})
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, text.encode(), 0)
        except OSError:                    # a full disk: the lock holds anyway, the text is informational
            pass
        self.fd = fd
        return self

    def release(self):
        import fcntl

        if self.fd is None:
            return
        fd, self.fd = self.fd, None
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def lock_folder(root: str | Path, command: str) -> DatasetLock:
    """Create ``root`` if needed and take its lock (``DatasetError`` naming the holder if held)."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ConfigError(f"--out {root}: exists and is not a folder")
    root.mkdir(parents=True, exist_ok=True)
    return DatasetLock(root, command).acquire()


class DatasetStore:
    """Owns one dataset folder while a build runs (one writer process, the build's driver, which
    holds the folder's lock until ``close``)."""

    def __init__(self, root: Path, manifest: dict, root_attrs: dict, categories: list[tuple[str, str]],
                 shard_bytes: int, compression: str, image_compression: str = "none"):
        self.root = root
        self.m = manifest
        self.root_attrs = root_attrs
        self.categories = categories
        self.shard_bytes = int(shard_bytes)
        self.compression = compression
        self.image_compression = image_compression
        self.lock: DatasetLock | None = None
        self.notes: list[str] = []                 # what opening repaired, for the build's report
        self.rebuilt: dict[str, str] = {}          # scene id -> why it must be built again

    # -- opening -------------------------------------------------------------------------------
    @classmethod
    def open(cls, root: str | Path, identity: dict, root_attrs: dict, categories: list[tuple[str, str]],
             order: list[str], shard_bytes: int, compression: str,
             image_compression: str = "none", command: str = "gg-data build-dataset",
             lock: "DatasetLock | None" = None) -> "DatasetStore":
        """Lock ``root`` (or create it) for a build with ``identity``; reconcile the manifest
        with the shards and staged files after a crash, a lost manifest or damage. ``root_attrs``
        go on every shard; ``categories`` are (name, shape class) in class-id order; ``order``
        is the pipeline's scene ids in build order. ``lock``: the folder's lock, already held by
        the caller (who releases it); else ``open`` takes it and ``close`` releases it."""
        root = Path(root)
        own = lock is None
        if own:
            lock = lock_folder(root, command)
        try:
            (root / SHARDS).mkdir(exist_ok=True)
            (root / STAGING).mkdir(exist_ok=True)
            notes = []
            path = root / MANIFEST
            m = None
            aside = None
            if path.exists():
                try:
                    m = parse_json(path.read_text())
                    bad = manifest_problems(m)
                    if bad:
                        raise ValueError("; ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else ""))
                except (ValueError, UnicodeDecodeError, RecursionError) as e:
                    aside = path.with_name(f"{MANIFEST}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}")
                    os.replace(path, aside)
                    notes.append(f"{path.name} was corrupt ({e}); kept as {aside.name}, rebuilt from the shards")
                    m = None
            if m is not None:
                _check_writable_version(m.get("schema_version", "0"), str(path))
                if m.get("identity") != identity or m.get("generator") != f"goalgrasp-data {__version__}":
                    raise ConfigError(f"--out {root}: holds a dataset built with other settings "
                                      f"({'; '.join(_settings_diff(m, identity))}); use another --out or the same pipeline")
            elif not notes and any((root / SHARDS).glob("shard-*.h5")):
                notes.append(f"{MANIFEST} was missing; rebuilt from the shards")
            fresh = {"schema_version": SCHEMA_VERSION, "generator": f"goalgrasp-data {__version__}",
                     "identity": identity, "scenes": {}, "shards": []}
            if "versions" in root_attrs:     # what a scene's bytes depend on (docs/synth.md): this run's
                fresh["versions"] = json.loads(root_attrs["versions"])
                if m is not None:
                    m["versions"] = fresh["versions"]      # each shard keeps its own in its root attributes
            store = cls(root, m if m is not None else fresh, root_attrs, categories, shard_bytes, compression,
                        image_compression)
            store.m["order"] = list(order)
            store.lock = lock if own else None
            store.notes = notes
            try:
                store._reconcile()
            except ConfigError:                       # refused (files of another build): as it was
                if aside is not None and not path.exists():
                    os.replace(aside, path)
                raise
            store._save()
            return store
        except BaseException:
            if own:
                lock.release()
            raise

    def close(self):
        """Release the folder's lock."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def _check_shard(self, path: Path) -> tuple[dict | None, dict[str, str]]:
        """(record, {scene id: problem}) of shard file ``path``; record None
        when the whole file is unusable. Raises ``ConfigError`` for a shard of other settings
        or of an older layout (those are left alone)."""
        import h5py

        try:
            info = read_shard_record(path)
        except DatasetError as e:
            return None, {"*": str(e)}
        where = f"{SHARDS}/{path.name}"
        ver = str(info.get("schema_version", ""))
        if ver and ver != SCHEMA_VERSION and info["record"] is None:
            raise DatasetError(f"{where}: a shard of dataset layout {ver}, which carries no shard record; this "
                               f"tool writes {SCHEMA_VERSION}: build into a new folder (validate, info, export and "
                               "the loaders still read the old one)")
        why = self._foreign(info, where)
        if why:
            return None, {"*": why}
        rec = info["record"]
        bad_rec = shard_record_problems(rec, path.name)
        if bad_rec:
            return None, {"*": f"{where}: no valid shard record ({bad_rec[0]}; a damaged file)"}
        bad = {}
        try:
            with h5py.File(path, "r") as f:
                for sid in rec["shard"]["scenes"]:
                    w = f"{where}: scene {sid}"
                    try:
                        g = f["scenes"][sid]
                    except READ_ERRORS:
                        bad[sid] = f"{w}: missing from the shard"
                        continue
                    try:
                        verified_scene(g, rec["scenes"].get(sid, {}).get("sha256"), SCHEMA_VERSION, w)
                    except DatasetError as e:
                        bad[sid] = str(e)
        except READ_ERRORS as e:
            return None, {"*": f"{where}: cannot open the shard ({e})"}
        return rec, bad

    def _foreign(self, info: dict, where: str) -> str | None:
        """Check the identity attributes (``_identity_attrs``) of a shard or staged file (``info``:
        its root attributes) against this build. Raises ``ConfigError`` naming the folder, the file
        and what differs when another build (other settings or tool version) wrote it; returns why
        it cannot be accounted for when an attribute is missing or unreadable (a damaged file, or
        one no build of ours wrote), else None."""
        mine = self._identity_attrs()
        for k in ("schema_version", "generator", "identity"):
            got = info.get(k)
            if isinstance(got, bytes):
                got = got.decode("utf-8", "replace")
            if not isinstance(got, str):
                return f"{where}: carries no {k} attribute (damaged, or not written by this build)"
            if k == "identity":
                try:
                    other = parse_json(got)
                except ValueError:
                    return f"{where}: its identity attribute is not JSON (damaged)"
                if other != self.m["identity"]:
                    diff = _identity_diff(other if isinstance(other, dict) else {}, self.m["identity"])
                    raise ConfigError(f"--out {self.root}: {where} was built with other settings "
                                      f"({'; '.join(diff)}; that build vs this one); use another --out or the same "
                                      "pipeline (nothing was changed)")
            elif got != mine[k]:
                raise ConfigError(f"--out {self.root}: {where} was built with other settings ({k} "
                                  f"{got!r} vs {mine[k]!r}); use another --out or the same pipeline (nothing was "
                                  "changed)")
        return None

    def _staged_identity(self, f: Path) -> str | None:
        """``_foreign`` for staged file ``f`` (its root attributes); a file that cannot be opened
        is left to the content check that follows."""
        import h5py

        try:
            with h5py.File(f, "r") as h:
                info = {k: h.attrs[k] for k in ("schema_version", "generator", "identity") if k in h.attrs}
        except READ_ERRORS:
            return None
        return self._foreign(info, f"{STAGING}/{f.name}")

    def _reconcile(self):
        """Bring manifest, shards and staged files in line after an interruption, a lost or
        stale manifest, or damage (see the module docstring). Checks first, then changes."""
        import h5py

        root, old = self.root, self.m
        files = {int(SHARD_NAME.match(f.name).group(1)): f for f in (root / SHARDS).glob("shard-*.h5")
                 if SHARD_NAME.match(f.name)}
        n = max([len(old["shards"])] + [k + 1 for k in files])
        kept, repair_from, checked = [], None, {}
        for i in range(n):
            f = files.get(i)
            listed = old["shards"][i] if i < len(old["shards"]) else None
            if f is None:
                if repair_from is None:
                    repair_from = i
                    if listed:
                        self.notes.append(f"{SHARDS}/{listed['name']} is listed in the manifest but missing; "
                                          "its scenes are rebuilt")
                continue
            rec, bad = self._check_shard(f)          # every file: refuse early on alien shards
            checked[i] = (rec, bad, listed)
            if repair_from is None and (rec is None or bad):
                repair_from = i
            if repair_from is None:
                kept.append(rec)
        scenes = {}
        for sid, e in old["scenes"].items():            # failed and staged; done ones come from records
            if e["status"] in ("failed", "staged"):
                scenes[sid] = e
        where_done = {}
        for rec in kept:
            for sid in rec["shard"]["scenes"]:
                if sid in where_done:
                    raise DatasetError(f"{root}: scene {sid} is in both {where_done[sid]} and {rec['shard']['name']}; "
                                       "move one of the two shards out of the folder and rerun")
                where_done[sid] = rec["shard"]["name"]
                scenes[sid] = dict(rec["scenes"][sid], status="done", shard=f"{SHARDS}/{rec['shard']['name']}")
        # shards from the first damaged or missing one on: good scenes back to staging
        unpack, aside = [], []
        for i in sorted(k for k in checked if repair_from is not None and k >= repair_from):
            rec, bad, listed = checked[i]
            f = files[i]
            if rec is None:
                lost = listed["scenes"] if listed else []
                why = bad["*"]
                self.notes.append(f"{why}: moved to {DAMAGED}/; {len(lost) or 'its'} scenes rebuilt")
                for sid in lost:
                    self.rebuilt[sid] = why
                aside.append(f)
                continue
            for sid, why in bad.items():
                self.rebuilt[sid] = why
                self.notes.append(why)
            if bad:
                aside.append(f)
            unpack.append((f, rec, [s for s in rec["shard"]["scenes"] if s not in bad]))
        for sid in self.rebuilt:
            if scenes.get(sid, {}).get("status") == "done":
                del scenes[sid]
        # staged files: keep the good ones (adopt those the manifest does not know)
        stale_staged = []
        # staged files are ours only with a scene id for a name (others are left alone) and this
        # build's identity: one of another build makes the build refuse, before anything changes
        staged_files = {f.stem: f for f in sorted((root / STAGING).glob("*.h5")) if is_scene_id(f.stem)}
        unaccounted = {sid: why for sid, f in staged_files.items() if (why := self._staged_identity(f))}
        unpacked = {sid for _, _, good in unpack for sid in good}
        for sid, f in staged_files.items():
            if sid in unpacked:                           # about to be overwritten by the shard's copy
                continue
            e = scenes.get(sid)
            if sid in unaccounted:                        # no identity: not adopted, kept aside
                self.notes.append(f"{unaccounted[sid]}: moved to {DAMAGED}/")
                aside.append(f)
                if e and e["status"] == "staged":
                    del scenes[sid]
                continue
            if sid in where_done:
                stale_staged.append(f)                    # a copy of a scene a good shard holds
                continue
            try:
                with h5py.File(f, "r") as h:
                    attrs, arrays = verified_scene(h["scenes"][sid],
                                                   e.get("sha256") if e and e["status"] == "staged" else None,
                                                   SCHEMA_VERSION, f"{STAGING}/{f.name}")
            except (DatasetError, *READ_ERRORS) as err:
                self.notes.append(f"{err}: moved to {DAMAGED}/")
                aside.append(f)
                if e and e["status"] == "staged":
                    del scenes[sid]
                continue
            if not (e and e["status"] == "staged"):
                scenes[sid] = {"index": int(attrs["index"]), "status": "staged", "shard": None,
                               "sha256": attrs["sha256"], "bytes": f.stat().st_size, "split": attrs["split"],
                               "objects": int(len(arrays["objects/object_id"])),
                               "grasps": int(len(arrays["grasps/width"]))}
        for sid, e in list(scenes.items()):
            if e["status"] == "staged" and sid not in staged_files and sid not in unpacked:
                del scenes[sid]                           # staged, file never renamed into place
        # changes, in an order that a kill at any point leaves repairable the same way
        for d in (root, root / SHARDS, root / STAGING):          # temporary files of dead writers
            for tmp in d.glob(".*.partial-*"):
                tmp.unlink(missing_ok=True)
        for f, rec, good in unpack:
            with h5py.File(f, "r") as src:
                for sid in good:
                    dst_path = root / STAGING / f"{sid}.h5"
                    tmp = dst_path.with_name(f".{dst_path.name}.partial-{os.getpid()}")
                    try:
                        with h5py.File(tmp, "w", libver=LIBVER) as dst:
                            self._mark(dst)
                            src.copy(src["scenes"][sid], dst.create_group("scenes"), name=sid)
                        os.replace(tmp, dst_path)
                    except (OSError, RuntimeError) as e:
                        tmp.unlink(missing_ok=True)
                        raise _disk_error(dst_path, e) from None
                    scenes[sid] = dict(rec["scenes"][sid], status="staged", shard=None)
        if aside:
            (root / DAMAGED).mkdir(exist_ok=True)
            stamp = time.strftime("%Y%m%d-%H%M%S")
            for f in aside:
                os.replace(f, root / DAMAGED / f"{f.parent.name}-{f.name}.{stamp}")
        self.m["scenes"] = scenes
        self.m["shards"] = [rec["shard"] for rec in kept]
        self._save()
        aside_set = set(aside)
        for f, _, _ in unpack:                            # every scene of it is staged now
            if f not in aside_set:
                f.unlink(missing_ok=True)
        for f in stale_staged:
            f.unlink(missing_ok=True)

    def _save(self):
        path = self.root / MANIFEST
        try:
            atomic_write_bytes(path, dump_json(self.m, indent=0, sort_keys=True).encode())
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
                self._mark(f)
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

    def _identity_attrs(self) -> dict:
        """What a staged file or a shard carries to say which build wrote it."""
        return {"schema_version": SCHEMA_VERSION, "generator": f"goalgrasp-data {__version__}",
                "identity": dump_json(self.m["identity"], sort_keys=True)}

    def _mark(self, h5file):
        for k, v in self._identity_attrs().items():
            h5file.attrs[k] = v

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
        entry = {"name": name, "scenes": (open_shard["scenes"] if open_shard else []) + take,
                 "bytes": int(total), "closed": bool(closes)}
        # the shard's own record: its manifest entries, from which a lost manifest is rebuilt
        record = {"shard": entry, "scenes": {sid: dict(self.m["scenes"][sid], status="done", shard=f"{SHARDS}/{name}")
                                             for sid in entry["scenes"]}}
        attrs = dict(self.root_attrs, identity=dump_json(self.m["identity"], sort_keys=True), git_commit=git_commit())
        record["root_sha256"] = root_hash(attrs, self.categories)
        try:
            with h5py.File(tmp, "w", libver=LIBVER) as dst:
                for k, v in attrs.items():
                    dst.attrs[k] = v
                cats = self.categories
                dst["categories/name"] = np.array([c.encode() for c, _ in cats], "S32")
                dst["categories/shape_class"] = np.array([s.encode() for _, s in cats], "S16")
                dst[SHARD_RECORD] = np.frombuffer(dump_json(record, sort_keys=True).encode(), np.uint8)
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


def _check_writable_version(version: str, where: str):
    """A build only adds to a dataset of exactly this layout version (readers accept the major)."""
    check_schema_version(version, where)
    if str(version) != SCHEMA_VERSION:
        raise DatasetError(f"{where}: dataset layout {version}; this tool writes {SCHEMA_VERSION} (what changed "
                           "between layouts: docs/dataset.md, 'Layout versions'): build into a new folder "
                           "(validate, info, export and the loaders still read the old one)")


def _settings_diff(m: dict, identity: dict) -> list[str]:
    diff = _identity_diff(m.get("identity") or {}, identity) if m.get("identity") != identity else []
    if m.get("generator") != f"goalgrasp-data {__version__}":
        diff.append(f"generator {m.get('generator')!r} vs goalgrasp-data {__version__}")
    return diff or ["identity differs"]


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
