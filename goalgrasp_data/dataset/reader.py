"""Reading a dataset folder: scenes by id, ``validate`` (schema and invariants) and ``info``.

Readers look scenes up through ``manifest.json`` and open shards read-only; only scenes with
status ``done`` are visible (staged ones belong to an unfinished build). ``scene`` checks each
scene against its content hash (arrays and attributes) before handing it out; a shard that
cannot be opened, or a scene that cannot be read or fails its hash, raises ``DatasetError``
naming the shard file and the scene, and ``scenes`` skips such scenes and records why, so
commands go on with the others.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from goalgrasp_data.dataset.record import (BOX_BITS, GRADED_GRID, OBSERVED_BITS, UNKNOWN_CLASS_ID, UNKNOWN_PREFIX,
                                           check_arrays, derived_success, graded_labels, observed_bits_staged,
                                           success_within_stroke, unknown_categories)
from goalgrasp_data.dataset.store import (MANIFEST, READ_ERRORS, REBUILD_HINT, SHARD_RECORD, SHARDS, STAGING,
                                          ChecksumMismatch, DatasetError, check_schema_version, layout_problems,
                                          manifest_problems, parse_json, read_datasets, read_scene_group, scene_hash,
                                          root_hash, shard_record_problems, verified_scene)


class DatasetReader:
    """A built dataset. ``scene_ids`` (done scenes, build order), ``scene(id)`` -> (attrs, arrays),
    ``root_attrs``. Shard handles are opened lazily and cached (one reader per process)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            shards = sorted((self.root / SHARDS).glob("shard-*.h5")) if (self.root / SHARDS).is_dir() else []
            if shards:
                raise DatasetError(f"{self.root}: {MANIFEST} is missing, but {SHARDS}/ holds {len(shards)} shards: "
                                   "rerun the `gg-data build-dataset` command that made it (same --pipeline and --out; "
                                   "--limit 0 builds nothing new): it rebuilds the manifest from the shards")
            raise DatasetError(f"{self.root}: not a dataset folder (no {MANIFEST}); build one with "
                               "`gg-data build-dataset --pipeline smoke --out DIR`")
        try:
            self.manifest = parse_json(path.read_text())
            bad = manifest_problems(self.manifest)
            if bad:
                raise ValueError("; ".join(bad[:3]) + (f" and {len(bad) - 3} more problems" if len(bad) > 3 else ""))
        except (OSError, ValueError, RecursionError) as e:
            raise DatasetError(f"{path}: corrupt manifest ({e}); rerun the `gg-data build-dataset` command that "
                               "made it (same --pipeline and --out; --limit 0 builds nothing new): it keeps this "
                               "file aside and rebuilds the manifest from the shards") from None
        self.schema_version = str(self.manifest.get("schema_version", "0"))
        check_schema_version(self.schema_version, str(path))
        sc = self.manifest["scenes"]
        self.scene_ids = [s for s in self.manifest.get("order", sorted(sc)) if sc.get(s, {}).get("status") == "done"]
        self._files = {}
        self._broken: dict[Path, str] = {}
        self._root_info: tuple[dict, list[str]] | None = None

    def shard_of(self, scene_id: str) -> Path:
        e = self.manifest["scenes"].get(scene_id)
        if e is None or e.get("status") != "done":
            have = self.scene_ids[:5]
            raise DatasetError(f"{self.root}: no scene {scene_id!r} in the dataset (status "
                               f"{e.get('status') if e else 'unknown'}); scenes are e.g. {have}")
        return self.root / e["shard"]

    def where(self, scene_id: str) -> str:
        """'<dataset>/shards/shard-NNNNN.h5: scene <id>', for messages."""
        return f"{self.shard_of(scene_id)}: scene {scene_id}"

    def _h5(self, path: Path):
        import h5py

        f = self._files.get(path)
        if f is None:
            if path in self._broken:
                raise DatasetError(self._broken[path])
            if not path.is_file():
                self._broken[path] = f"{path}: shard listed in the manifest is missing; {REBUILD_HINT}"
                raise DatasetError(self._broken[path])
            try:
                f = h5py.File(path, "r")
                version = f.attrs.get("schema_version", "0")
            except READ_ERRORS as e:
                self._broken[path] = f"{path}: cannot open the shard ({type(e).__name__}: {e}); {REBUILD_HINT}"
                raise DatasetError(self._broken[path]) from None
            check_schema_version(version.decode("utf-8", "replace") if isinstance(version, bytes) else version,
                                 str(path))
            self._files[path] = f
        return f

    def group(self, scene_id: str):
        import h5py

        f = self._h5(self.shard_of(scene_id))
        try:
            link = f["scenes"].get(scene_id, getlink=True)
            if link is not None and not isinstance(link, h5py.HardLink):     # never opens another file
                raise DatasetError(f"{self.where(scene_id)}: the scene is a {type(link).__name__}, not a group "
                                   f"of the shard; a dataset we built never holds one; {REBUILD_HINT}")
            return f["scenes"][scene_id]
        except READ_ERRORS as e:
            raise DatasetError(f"{self.where(scene_id)}: missing or unreadable ({type(e).__name__}: {e}); "
                               f"{REBUILD_HINT}") from None

    def _version_of(self, f) -> str:
        try:
            v = f.attrs.get("schema_version", self.schema_version)
        except READ_ERRORS as e:
            raise DatasetError(f"{f.filename}: root attribute schema_version unreadable ({type(e).__name__}: {e}); "
                               f"{REBUILD_HINT}") from None
        return str(v.decode("utf-8", "replace") if isinstance(v, bytes) else v)

    def scene(self, scene_id: str, verify: bool = True) -> tuple[dict, dict[str, np.ndarray]]:
        """(attrs, arrays) of a scene; with ``verify`` (default) checked against its content hash.
        Raises ``DatasetError`` naming the shard and scene when it cannot be read, was changed or
        lacks a dataset the layout requires (with or without ``verify``)."""
        g = self.group(scene_id)
        if verify:
            return verified_scene(g, self.manifest["scenes"][scene_id].get("sha256"), self._version_of(g.file),
                                  self.where(scene_id))
        try:
            attrs, arrays = read_scene_group(g)
        except READ_ERRORS as e:
            raise DatasetError(f"{self.where(scene_id)}: unreadable ({type(e).__name__}: {e}); {REBUILD_HINT}") from None
        bad = layout_problems(arrays)
        if bad:
            raise DatasetError(f"{self.where(scene_id)}: damaged ({'; '.join(bad[:3])}); {REBUILD_HINT}")
        return attrs, arrays

    def scenes(self, ids=None, verify: bool = True, problems: dict | None = None):
        """Yield (scene id, attrs, arrays) of ``ids`` (default all); a scene that cannot be read or
        fails its hash is skipped and its message stored in ``problems[scene_id]``."""
        for sid in self.scene_ids if ids is None else ids:
            try:
                attrs, arrays = self.scene(sid, verify)
            except DatasetError as e:
                if problems is None:
                    raise
                problems[sid] = str(e)
                continue
            yield sid, attrs, arrays

    @property
    def shards(self) -> list[Path]:
        return [self.root / SHARDS / s["name"] for s in self.manifest["shards"]]

    def _from_shards(self, read, what: str):
        """``read(h5 file)`` of the first shard where it succeeds (the root attributes and
        categories are the same on every shard, so a damaged one is passed over); None when there
        is no shard; ``DatasetError`` naming each shard's problem when it fails on all."""
        errors = []
        for p in self.shards:
            try:
                return read(self._h5(p))
            except DatasetError as e:
                errors.append(str(e))
            except READ_ERRORS as e:
                errors.append(f"{p}: {what} unreadable ({type(e).__name__}: {e})")
        if errors:
            raise DatasetError(f"{self.root}: no shard has readable {what}: " + "; ".join(errors[:3]) +
                               f"; {REBUILD_HINT}")
        return None

    def _root(self) -> tuple[dict, list[str]]:
        """(root attributes, category names) of the first shard where they read, their JSON parses
        and they match the shard record's ``root_sha256`` (``_read_root``)."""
        if self._root_info is None:
            self._root_info = self._from_shards(_read_root, "root attributes and categories") or ({}, [])
        return self._root_info

    @property
    def root_attrs(self) -> dict:
        """The root attributes (``schemas/dataset/hdf5.v1.json``, root_attrs) as plain values, of
        the first shard whose root attributes are intact (``_root``)."""
        return self._root()[0]

    def catalogue(self) -> dict | None:
        """The record (``synth.catalogue.Catalogue.record()``: classes, shape classes, sha256) of
        the catalogue the dataset was built with (root attribute ``catalogue``), or None for a
        dataset built before it was recorded."""
        v = self.root_attrs.get("catalogue")
        if v is None:
            return None
        rec = json.loads(v)                          # parsed by _read_root_attrs already
        if not isinstance(rec, dict):
            raise DatasetError(f"{self.root}: root attribute catalogue is not a catalogue record")
        return rec

    def categories(self) -> list[str]:
        """The class names (``categories/name``, class-id order), from the shard of ``root_attrs``.
        ``unknown:<shape_class>`` objects (class id -1) are not among them: ``unknown_categories``."""
        return self._root()[1]

    def unknown_categories(self) -> dict[str, str]:
        """{``unknown:<shape_class>``: shape class}: the categories of objects no catalogue class
        explains (class id -1), from the root attribute ``unknown_categories``; for a dataset
        written before it was recorded, every shape class's (``record.unknown_categories``)."""
        v = self.root_attrs.get("unknown_categories")
        if v is None:
            return unknown_categories()
        rec = json.loads(v)                          # parsed by _read_root already
        if _unknown_record_problem(rec):
            raise DatasetError(f"{self.root}: root attribute unknown_categories: {_unknown_record_problem(rec)}; "
                               f"{REBUILD_HINT}")
        return dict(rec)

    def close(self):
        for f in self._files.values():
            try:
                f.close()
            except READ_ERRORS:
                pass
        self._files.clear()

    def __getstate__(self):                  # a reader sent to a DataLoader worker reopens its files
        d = dict(self.__dict__)
        d["_files"] = {}
        return d


#: root attributes holding JSON (a shard whose copy does not parse is passed over by the readers)
JSON_ROOT_ATTRS = ("pipeline", "identity", "gripper", "grasp_config", "grasp_kinds", "filter_bits", "rcv_model",
                   "catalogue", "sim_outcomes", "sim_config", "unknown_categories")


def _unknown_record_problem(rec) -> str | None:
    """What is wrong with a root attribute ``unknown_categories`` (parsed), or None: it must be
    {``unknown:<shape_class>``: shape class} over shape classes of ``scene.model.ShapeClass``."""
    known = set(unknown_categories().values())
    if not isinstance(rec, dict):
        return f"not a {{name: shape class}} object ({type(rec).__name__})"
    for name, sc in rec.items():
        if not isinstance(sc, str) or sc not in known or name != f"{UNKNOWN_PREFIX}{sc}":
            return f"{name!r}: {sc!r} is not unknown:<shape class> of a shape class ({', '.join(sorted(known))})"
    return None


def _read_root(f, check: bool = True) -> tuple[dict, list[str]]:
    """A shard's root attributes as plain values and its category names; ``ValueError`` when a
    JSON-valued attribute does not parse or (with ``check``) they differ from the shard record's
    ``root_sha256``."""
    out = {}
    for k, v in f.attrs.items():
        v = v.item() if isinstance(v, np.generic) else v
        if isinstance(v, bytes):
            v = v.decode("utf-8")
        if k in JSON_ROOT_ATTRS:
            if not isinstance(v, str):
                raise ValueError(f"root attribute {k} is not text")
            json.loads(v)
        out[k] = v
    names = [c.decode("utf-8") for c in f["categories/name"][()]]
    shapes = [c.decode("utf-8") for c in f["categories/shape_class"][()]] if "categories/shape_class" in f else []
    if check and SHARD_RECORD in f:
        rec = parse_json(bytes(f[SHARD_RECORD][()]).decode())
        want = rec.get("root_sha256") if isinstance(rec, dict) else None
        if want is not None and want != root_hash(out, list(zip(names, shapes, strict=True))):
            raise ValueError("root attributes or categories changed since the build (root_sha256)")
    return out, names


def _check_catalogue_attr(f, name: str) -> list[str]:
    """Problems of a shard's root attribute ``catalogue`` (a ``Catalogue.record()``): its classes
    and shape classes must be the shard's ``categories/name`` / ``shape_class`` (class-id order)
    and its sha256 theirs. A shard without it (built before it was recorded) is not a problem."""
    import hashlib

    if "catalogue" not in f.attrs:
        return []
    try:
        rec = json.loads(f.attrs["catalogue"])
        classes, shapes = list(rec["classes"]), dict(rec["shape_classes"])
    except (ValueError, KeyError, TypeError) as e:
        return [f"{name}: root attribute catalogue is not a catalogue record ({type(e).__name__}: {e})"]
    out = []
    names = [c.decode() for c in f["categories/name"][()]] if "categories/name" in f else []
    sc = [c.decode() for c in f["categories/shape_class"][()]] if "categories/shape_class" in f else []
    if classes != names or [shapes.get(c) for c in classes] != sc:
        out.append(f"{name}: root attribute catalogue (classes {classes}) disagrees with categories/name {names} "
                   "and categories/shape_class")
    h = hashlib.sha256(json.dumps({"classes": classes, "shape_classes": shapes}, sort_keys=True).encode()).hexdigest()
    if rec.get("sha256") != h:
        out.append(f"{name}: root attribute catalogue's sha256 is not that of its classes and shape classes "
                   "(edited after the build)")
    return out


def validate_dataset(root: str | Path) -> list[str]:
    """Every problem found in a dataset: manifest <-> shards (and each shard's own record),
    the layout spec, the invariants of every scene (``record.check_arrays``) and each scene's
    content hash (arrays and, from layout 1.1, attributes). [] = valid."""
    from goalgrasp_data.schemas import validate_json

    r = DatasetReader(root)
    out = [f"manifest.json: {p}" for p in validate_json(r.manifest, "dataset/manifest.v1")]
    listed = {}
    for s in r.manifest["shards"]:
        for sid in s["scenes"]:
            listed[sid] = f"{SHARDS}/{s['name']}"
    for sid, e in r.manifest["scenes"].items():
        if e["status"] == "done" and listed.get(sid) != e["shard"]:
            out.append(f"manifest: scene {sid} says shard {e['shard']}, shard list says {listed.get(sid)}")
    for path, entry in zip(r.shards, r.manifest["shards"], strict=True):
        try:
            f = r._h5(path)
        except DatasetError as e:
            out.append(f"{path.name}: cannot open ({e})")
            continue
        try:
            for key in ("schema_version", "generator", "pipeline", "gripper", "seed"):
                if key not in f.attrs:
                    out.append(f"{path.name}: root attribute {key!r} missing")
            want = {sid for sid, sh in listed.items() if sh == f"{SHARDS}/{path.name}"}
            have = set(f["scenes"].keys()) if "scenes" in f else set()
            if have != want:
                out.append(f"{path.name}: holds scenes {sorted(have - want)[:5]} not in the manifest and lacks "
                           f"{sorted(want - have)[:5]} (an interrupted build: rerun it)")
            out += _check_catalogue_attr(f, path.name)
            try:
                _read_root(f)
            except (ValueError, KeyError) as e:
                out.append(f"{path.name}: {e}")
            if SHARD_RECORD in f:
                rec = parse_json(bytes(f[SHARD_RECORD][()]).decode())
                bad = shard_record_problems(rec, path.name)
                if bad:
                    out.append(f"{path.name}: its shard record is damaged ({bad[0]})")
                elif rec["shard"]["scenes"] != entry["scenes"] or any(
                        rec["scenes"][sid].get("sha256") != r.manifest["scenes"].get(sid, {}).get("sha256")
                        for sid in entry["scenes"]):
                    out.append(f"{path.name}: its shard record disagrees with manifest.json (a stale manifest: "
                               "rerun the build to rebuild it from the shards)")
            elif r._version_of(f) != "1.0.0":
                out.append(f"{path.name}: no {SHARD_RECORD} (required from layout 1.1)")
        except READ_ERRORS as e:
            out.append(f"{path.name}: unreadable ({type(e).__name__}: {e})")
    try:                                   # the intact root attributes; else (each shard's problem is listed
        ra, cats = r._root()               # above) the first that parse, so that the scene checks still run
    except DatasetError:
        try:
            ra, cats = r._from_shards(lambda f: _read_root(f, check=False), "root attributes") or ({}, [])
        except DatasetError:
            ra, cats = {}, []
    stroke = (0.0, 0.1)
    try:
        stroke = tuple(float(x) for x in json.loads(ra.get("gripper", "{}")).get("stroke_m", stroke))[:2]
    except (ValueError, TypeError, AttributeError) as e:
        out.append(f"root attribute gripper: {e}")
    try:                                   # the unknown:<shape_class> names objects may have (class id -1)
        unknown = json.loads(ra["unknown_categories"]) if "unknown_categories" in ra else unknown_categories()
        bad = _unknown_record_problem(unknown)
    except ValueError as e:
        unknown, bad = {}, str(e)
    if bad:
        out.append(f"root attribute unknown_categories: {bad}")
        unknown = {}
    try:                                   # the filter bits the shards declare (root attribute filter_bits)
        known = sum(int(k) for k in json.loads(ra.get("filter_bits", "{}")))
    except (ValueError, TypeError, AttributeError):
        known = None
    for sid in r.scene_ids:
        try:
            out += _validate_scene(r, sid, stroke, known, cats, unknown)
        except DatasetError as e:
            out.append(f"{sid}: cannot read ({e})")
        except (*READ_ERRORS, IndexError, AttributeError, ArithmeticError) as e:   # damaged beyond the checks
            out.append(f"{sid}: cannot check ({type(e).__name__}: {e}; in {r.shard_of(sid).name})")
    r.close()
    return out


def _validate_scene(r: DatasetReader, sid: str, stroke, known: int | None, cats: list[str],
                    unknown: dict[str, str]) -> list[str]:
    """The problems of one scene of ``r`` (``validate_dataset``). ``cats``: the class names
    (class-id order); ``unknown``: {``unknown:<shape_class>``: shape class} the dataset records."""
    out = []
    g = r.group(sid)
    version = r._version_of(g.file)
    try:
        attrs, arrays = read_scene_group(g)
    except READ_ERRORS as e:
        return [f"{sid}: cannot read ({r.where(sid)}: unreadable ({type(e).__name__}: {e}))"]
    out += check_arrays(arrays, sid, stroke)
    try:
        read_datasets(g, sorted(arrays), check=True)
    except ChecksumMismatch as e:
        out.append(f"{sid}: {e} (in {r.shard_of(sid).name})")
    except READ_ERRORS:
        pass
    h = scene_hash(attrs, arrays, version)
    if attrs.get("sha256") != h or r.manifest["scenes"][sid].get("sha256") != h:
        out.append(f"{sid}: content hash does not match the one recorded at build time (data or attributes "
                   f"changed on disk, in {r.shard_of(sid).name})")
    fb = arrays.get("grasps/filter_bits")
    if known is not None and fb is not None and len(fb):
        stray = int(np.bitwise_or.reduce(fb.astype(np.int64))) & ~known
        if stray:
            out.append(f"{sid}/grasps/filter_bits: bits {stray} are not named in the root attribute filter_bits "
                       f"(known: {known})")
        both = int(np.count_nonzero(((fb & OBSERVED_BITS) != 0) & ((fb & BOX_BITS) != 0)))
        if both and observed_bits_staged(version):
            out.append(f"{sid}/grasps/filter_bits: {both} candidates carry an observed bit (64/128) beside a box "
                       "bit (1-32); from layout 1.2 the observed checks run only where every box filter passed")
    ok, w = arrays.get("grasps/quality/success"), arrays.get("grasps/width")
    if ok is not None and w is not None and len(ok) == len(w) and success_within_stroke(version):
        wide = int(np.count_nonzero(ok & (w > stroke[1] + 1e-6)))
        if wide:
            out.append(f"{sid}/grasps/quality/success: {wide} grasps wider than the gripper's stroke "
                       f"({stroke[1] * 1e3:.0f} mm) are marked successful; from layout 1.3 they are not")
    mu = arrays.get("grasps/quality/min_mu")
    if ok is not None and mu is not None and w is not None and graded_labels(version) \
            and all(f"grasps/quality/{k}" in arrays for k in ("collision", "contact_both")):
        off_grid = ~(np.isin(mu, np.array(GRADED_GRID, np.float32)) | np.isposinf(mu))
        if off_grid.any():
            out.append(f"{sid}/grasps/quality/min_mu: {int(off_grid.sum())} values off the graded grid "
                       f"0.1..1.0 (e.g. {float(mu[off_grid][0]):.4g}); from layout 1.4 min_mu is on it, inf if none")
        want = derived_success(mu, arrays["grasps/quality/collision"], arrays["grasps/quality/contact_both"], w,
                               stroke[1])
        differ = int(np.count_nonzero(want != ok))
        if differ:
            out.append(f"{sid}/grasps/quality/success: {differ} grasps disagree with the success derived from "
                       "min_mu (min_mu <= 0.4, no collision, both fingers on the target, within the stroke)")
    out += _check_classes(sid, arrays, cats, unknown)
    return out


def _check_classes(sid: str, arrays: dict, cats: list[str], unknown: dict[str, str]) -> list[str]:
    """Problems of a scene's class ids: each in [0, len(cats)) naming its object's category, or
    ``UNKNOWN_CLASS_ID`` (objects only, not ground truth) on an ``unknown:<shape_class>`` category
    that ``unknown`` records, stored with that shape class."""
    out, n_cat = [], len(cats)
    for pre in ("objects", "gt_objects"):
        c = arrays.get(f"{pre}/class_id")
        if c is None or not len(c):
            continue
        c = c.astype(np.int64)
        unk = c == UNKNOWN_CLASS_ID if pre == "objects" else np.zeros(len(c), bool)
        if np.any(~unk & ((c < 0) | (c >= n_cat))):
            allowed = f" or {UNKNOWN_CLASS_ID} (an unknown:<shape_class> object)" if pre == "objects" else ""
            out.append(f"{sid}/{pre}/class_id: class ids outside [0, {n_cat}){allowed}")
            continue
        names = arrays.get(f"{pre}/category")
        if names is None or len(names) != len(c):
            continue                                # check_arrays reports the length
        names = [x.decode("utf-8", "replace") for x in names]
        shapes = arrays.get(f"{pre}/shape_class")
        shapes = [x.decode("utf-8", "replace") for x in shapes] if shapes is not None and len(shapes) == len(c) \
            else None
        for j in np.flatnonzero(unk):
            name = names[j]
            if name not in unknown:
                out.append(f"{sid}/{pre}/class_id: object {j} has class id {UNKNOWN_CLASS_ID}, which only an "
                           f"unknown:<shape_class> category recorded in the root attribute unknown_categories "
                           f"has, but its category is {name!r}")
            elif shapes is not None and shapes[j] != unknown[name]:
                out.append(f"{sid}/{pre}/shape_class: object {j} ({name}) has shape class {shapes[j]!r}, "
                           f"its name says {unknown[name]!r}")
        wrong = [int(j) for j in np.flatnonzero(~unk) if names[j] != cats[c[j]]]
        if wrong:
            j = wrong[0]
            out.append(f"{sid}/{pre}/category: {len(wrong)} objects' category is not the class their class id "
                       f"names (object {j}: {names[j]!r}, class id {c[j]} = {cats[c[j]]!r})")
    return out


def dataset_info(root: str | Path) -> dict:
    """Counts per category, shape class and split; grasps per object; failures and reasons; size."""
    r = DatasetReader(root)
    sc = r.manifest["scenes"]
    cat, shape, split, mix = Counter(), Counter(), Counter(), Counter()
    cat_gt = Counter()
    per_obj, acc_obj, succ, sim_n = [], [], [], []
    n_grasps = n_acc = 0
    unreadable = {}
    for sid in r.scene_ids:
        try:
            counts = _scene_counts(r.group(sid))
        except (DatasetError, *READ_ERRORS, IndexError, AttributeError) as e:
            msg = str(e) if isinstance(e, DatasetError) else f"{r.where(sid)}: unreadable ({type(e).__name__}: {e})"
            unreadable[sid] = msg
            continue
        g_split, g_mix, cats_, shapes_, gt_cats, off, acc, succ_, sim_, acc_per = counts
        split[g_split] += 1
        mix[g_mix] += 1
        cat.update(cats_)
        shape.update(shapes_)
        cat_gt.update(gt_cats)
        per_obj += np.diff(off).tolist()
        acc_obj += acc_per.tolist()
        n_grasps += len(acc)
        n_acc += int(acc.sum())
        if succ_ is not None:
            succ.append(succ_)
        if sim_ is not None:
            sim_n.append(sim_)
    failed = {s: e.get("reason", "") for s, e in sc.items() if e["status"] == "failed"}
    staged = [s for s, e in sc.items() if e["status"] == "staged"]
    size = sum(p.stat().st_size for p in r.root.rglob("*") if p.is_file())
    po = np.array(per_obj) if per_obj else np.zeros(0)
    ao = np.array(acc_obj) if acc_obj else np.zeros(0)
    info = {
        "dataset": r.root.name, "schema_version": r.manifest["schema_version"],
        "generator": r.manifest["generator"], "pipeline": r.manifest["identity"]["config"].get("name"),
        "scenes": {"planned": len(r.manifest.get("order", [])), "done": len(r.scene_ids), "failed": len(failed),
                   "staged": len(staged)},
        "shards": len(r.shards), "size_mb": round(size / 1e6, 2),
        "splits": dict(sorted(split.items())), "mix": dict(sorted(mix.items())),
        "objects": int(len(po)), "objects_per_category": dict(sorted(cat.items())),
        "gt_objects_per_category": dict(sorted(cat_gt.items())),
        "objects_per_shape_class": dict(sorted(shape.items())),
        # objects no catalogue class explains (class id -1), by their unknown:<shape_class> category
        "unknown_objects": {c: n for c, n in sorted(cat.items()) if c.startswith(UNKNOWN_PREFIX)},
        "grasps": {"candidates": int(n_grasps), "accepted": int(n_acc),
                   "per_object_mean": round(float(po.mean()), 1) if len(po) else 0.0,
                   "accepted_per_object_mean": round(float(ao.mean()), 1) if len(ao) else 0.0,
                   "accepted_per_object_median": float(np.median(ao)) if len(ao) else 0.0,
                   "objects_without_accepted": int((ao == 0).sum())},
        "failures": dict(sorted(failed.items())),
        "failure_reasons": dict(Counter(_reason_kind(v) for v in failed.values()).most_common()),
        "unreadable": dict(sorted(unreadable.items())),
        "catalogue": _catalogue_info(r),
        "incomplete": dataset_gaps(root),
    }
    if succ:
        s, a = np.sum(succ, axis=0)
        info["grasps"]["accepted_analytic_success"] = round(float(s / max(a, 1)), 3)
    if sim_n:
        rep, held = np.sum(sim_n, axis=0)
        info["grasps"]["sim_replayed"] = int(rep)
        info["grasps"]["sim_held"] = round(float(held / max(rep, 1)), 3)
    if staged:
        info["note"] = f"{len(staged)} scenes are staged but not packed: the build was interrupted; rerun it"
    r.close()
    return info


def _catalogue_info(r) -> dict | None:
    """What ``info`` says of the catalogue the dataset was built with: classes, shape classes, sha256."""
    try:
        rec = r.catalogue()
    except DatasetError as e:
        return {"error": str(e)}
    return None if rec is None else {k: rec.get(k) for k in ("classes", "shape_classes", "sha256")}


INFO_FIELDS = ("objects/category", "objects/shape_class", "gt_objects/category", "objects/grasp_offsets",
               "grasps/filter_bits", "grasps/quality/success", "grasps/sim/outcome")


def _scene_counts(g):
    """What ``info`` counts of one scene group (reads its small arrays only, not the images, each
    checked against its crc32): split, mix, categories, shape classes, gt categories, grasp
    offsets, accepted (0/1), analytic success of the accepted (or None), physics replay
    (replayed, held) (or None) and accepted grasps per object. ``ValueError`` when the arrays are
    damaged or disagree."""
    a = read_datasets(g, INFO_FIELDS, check=True)
    if a is None:                                    # layout 1.0: no crc32 (validate hashes the scenes)
        a = read_datasets(g, INFO_FIELDS)
    for name in ("objects/category", "objects/shape_class", "objects/grasp_offsets", "grasps/filter_bits"):
        if name not in a:
            raise ValueError(f"{name} missing")
    cats = [c.decode("utf-8", "replace") for c in a["objects/category"]]
    shapes = [c.decode("utf-8", "replace") for c in a["objects/shape_class"]]
    gt = [c.decode("utf-8", "replace") for c in a.get("gt_objects/category", [])]
    off, fb = a["objects/grasp_offsets"].astype(np.int64), a["grasps/filter_bits"]
    if len(cats) != len(shapes) or off.ndim != 1 or len(off) != len(cats) + 1 or off[0] != 0 or \
            np.any(np.diff(off) < 0) or off[-1] != len(fb):
        raise ValueError("objects and grasps arrays disagree in length")
    acc = (fb == 0).astype(np.int64)
    succ = None
    if "grasps/quality/success" in a:
        q = a["grasps/quality/success"]
        succ = (int((q & (fb == 0)).sum()), int(acc.sum()))
    sim = None
    if "grasps/sim/outcome" in a:
        so = a["grasps/sim/outcome"]
        sim = (int((so >= 0).sum()), int((so == 0).sum()))
    cs = np.concatenate([[0], np.cumsum(acc)])
    split, mix = g.attrs["split"], g.attrs["mix"]
    return (str(split), str(mix) or "-", cats, shapes, gt, off, acc, succ, sim, cs[off[1:]] - cs[off[:-1]])


def dataset_gaps(root: str | Path) -> str | None:
    """Why a dataset is not complete, or None: no scene built, failed scenes (they are retried by
    the next build), scenes staged but not packed (an interrupted build), or planned scenes never
    tried. ``validate`` and ``info`` exit 3 with this message (a dataset may be valid and still
    not what its pipeline planned)."""
    r = DatasetReader(root)
    sc, order = r.manifest["scenes"], r.manifest.get("order", [])
    failed = sorted(s for s, e in sc.items() if e["status"] == "failed")
    staged = [s for s, e in sc.items() if e["status"] == "staged"]
    untried = [s for s in order if s not in sc]
    done = len(r.scene_ids)
    if not (failed or staged or untried) and done:
        return None
    parts = [f"{done} of {len(order) or len(sc)} planned scenes built"]
    if failed:
        parts.append(f"{len(failed)} failed ({', '.join(failed[:5])}{', ...' if len(failed) > 5 else ''}; "
                     "`gg-data info` says why)")
    if staged:
        parts.append(f"{len(staged)} staged but not packed")
    if untried:
        parts.append(f"{len(untried)} not built yet")
    return (f"{r.root}: not complete: " + ", ".join(parts) +
            "; fix what failed and rerun the same `gg-data build-dataset` command to finish it")


def _reason_kind(reason: str) -> str:
    """What kind of failure a reason is, for counting: the problem after a leading file name."""
    if not reason:
        return "unknown"
    head, _, rest = reason.partition(": ")
    if rest and ("/" in head or "." in head):          # "<file>: <problem>" (CaptureError)
        head = f"{Path(head).name}: {rest}"
    return head if len(head) < 70 else head[:67] + "..."


def staging_files(root: str | Path) -> list[Path]:
    return sorted((Path(root) / STAGING).glob("*.h5"))
