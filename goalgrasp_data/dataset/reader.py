"""Reading a dataset folder: scenes by id, ``validate`` (schema and invariants) and ``info``.

Readers look scenes up through ``manifest.json`` and open shards read-only; only scenes with
status ``done`` are visible (staged ones belong to an unfinished build).
"""

from __future__ import annotations

import json
import subprocess
from collections import Counter
from functools import lru_cache
from pathlib import Path

import numpy as np

from goalgrasp_data.dataset.record import check_arrays, content_hash
from goalgrasp_data.dataset.store import MANIFEST, SHARDS, STAGING, DatasetError, check_schema_version, read_scene_group


@lru_cache(maxsize=1)
def git_commit() -> str:
    """The commit of this checkout, '' when not in a git checkout (an installed wheel)."""
    here = Path(__file__).resolve().parents[2]
    if not (here / ".git").exists():
        return ""
    try:
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


class DatasetReader:
    """A built dataset. ``scene_ids`` (done scenes, build order), ``scene(id)`` -> (attrs, arrays),
    ``root_attrs``. Shard handles are opened lazily and cached (one reader per process)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            raise DatasetError(f"{self.root}: not a dataset folder (no {MANIFEST}); build one with "
                               "`gg-data build-dataset --pipeline smoke --out DIR`")
        try:
            self.manifest = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: corrupt manifest ({e})") from None
        check_schema_version(self.manifest.get("schema_version", "0"), str(path))
        sc = self.manifest["scenes"]
        self.scene_ids = [s for s in self.manifest.get("order", sorted(sc)) if sc.get(s, {}).get("status") == "done"]
        self._files = {}

    def shard_of(self, scene_id: str) -> Path:
        e = self.manifest["scenes"].get(scene_id)
        if e is None or e.get("status") != "done":
            have = self.scene_ids[:5]
            raise DatasetError(f"{self.root}: no scene {scene_id!r} in the dataset (status "
                               f"{e.get('status') if e else 'unknown'}); scenes are e.g. {have}")
        return self.root / e["shard"]

    def _h5(self, path: Path):
        import h5py

        f = self._files.get(path)
        if f is None:
            if not path.is_file():
                raise DatasetError(f"{path}: shard listed in the manifest is missing")
            f = self._files[path] = h5py.File(path, "r")
            check_schema_version(f.attrs.get("schema_version", "0"), str(path))
        return f

    def group(self, scene_id: str):
        return self._h5(self.shard_of(scene_id))["scenes"][scene_id]

    def scene(self, scene_id: str) -> tuple[dict, dict[str, np.ndarray]]:
        return read_scene_group(self.group(scene_id))

    @property
    def shards(self) -> list[Path]:
        return [self.root / SHARDS / s["name"] for s in self.manifest["shards"]]

    @property
    def root_attrs(self) -> dict:
        if not self.shards:
            return {}
        f = self._h5(self.shards[0])
        return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}

    def categories(self) -> list[str]:
        if not self.shards:
            return []
        return [c.decode() for c in self._h5(self.shards[0])["categories/name"][()]]

    def close(self):
        for f in self._files.values():
            f.close()
        self._files.clear()

    def __getstate__(self):                  # a reader sent to a DataLoader worker reopens its files
        d = dict(self.__dict__)
        d["_files"] = {}
        return d


def validate_dataset(root: str | Path) -> list[str]:
    """Every problem found in a dataset: manifest <-> shards, the layout spec, the invariants
    of every scene (``record.check_arrays``) and each scene's content hash. [] = valid."""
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
    for path in r.shards:
        try:
            f = r._h5(path)
        except (OSError, DatasetError) as e:
            out.append(f"{path.name}: cannot open ({e})")
            continue
        for key in ("schema_version", "generator", "pipeline", "gripper", "seed"):
            if key not in f.attrs:
                out.append(f"{path.name}: root attribute {key!r} missing")
        want = {sid for sid, sh in listed.items() if sh == f"{SHARDS}/{path.name}"}
        have = set(f["scenes"].keys()) if "scenes" in f else set()
        if have != want:
            out.append(f"{path.name}: holds scenes {sorted(have - want)[:5]} not in the manifest and lacks "
                       f"{sorted(want - have)[:5]} (an interrupted build: rerun it)")
    stroke = (0.0, 0.1)
    try:
        stroke = tuple(json.loads(r.root_attrs.get("gripper", "{}")).get("stroke_m", stroke))
    except (ValueError, DatasetError):
        pass
    n_cat = len(r.categories())
    for sid in r.scene_ids:
        try:
            attrs, arrays = r.scene(sid)
        except (OSError, KeyError, DatasetError) as e:
            out.append(f"{sid}: cannot read ({e})")
            continue
        out += check_arrays(arrays, sid, stroke)
        h = content_hash(arrays)
        if attrs.get("sha256") != h or r.manifest["scenes"][sid].get("sha256") != h:
            out.append(f"{sid}: content hash does not match the one recorded at build time (data changed on disk)")
        for key in ("objects/class_id", "gt_objects/class_id"):
            c = arrays.get(key)
            if c is not None and len(c) and (c.min() < 0 or c.max() >= n_cat):
                out.append(f"{sid}/{key}: class ids outside [0, {n_cat})")
    r.close()
    return out


def dataset_info(root: str | Path) -> dict:
    """Counts per category, shape class and split; grasps per object; failures and reasons; size."""
    r = DatasetReader(root)
    sc = r.manifest["scenes"]
    cat, shape, split, mix = Counter(), Counter(), Counter(), Counter()
    cat_gt = Counter()
    per_obj, acc_obj, succ, sim_n = [], [], [], []
    n_grasps = n_acc = 0
    for sid in r.scene_ids:
        g = r.group(sid)
        split[g.attrs["split"]] += 1
        mix[g.attrs["mix"] or "-"] += 1
        for c, s in zip(g["objects/category"][()], g["objects/shape_class"][()], strict=True):
            cat[c.decode()] += 1
            shape[s.decode()] += 1
        if "gt_objects/category" in g:
            cat_gt.update(c.decode() for c in g["gt_objects/category"][()])
        off = g["objects/grasp_offsets"][()]
        fb = g["grasps/filter_bits"][()]
        acc = (fb == 0).astype(np.int64)
        cs = np.concatenate([[0], np.cumsum(acc)])
        per_obj += np.diff(off).tolist()
        acc_obj += (cs[off[1:]] - cs[off[:-1]]).tolist()
        n_grasps += len(fb)
        n_acc += int(acc.sum())
        if "grasps/quality/success" in g:
            q = g["grasps/quality/success"][()]
            succ.append((int((q & (fb == 0)).sum()), int(acc.sum())))
        if "grasps/sim/outcome" in g:
            so = g["grasps/sim/outcome"][()]
            sim_n.append((int((so >= 0).sum()), int((so == 0).sum())))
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
        "grasps": {"candidates": int(n_grasps), "accepted": int(n_acc),
                   "per_object_mean": round(float(po.mean()), 1) if len(po) else 0.0,
                   "accepted_per_object_mean": round(float(ao.mean()), 1) if len(ao) else 0.0,
                   "accepted_per_object_median": float(np.median(ao)) if len(ao) else 0.0,
                   "objects_without_accepted": int((ao == 0).sum())},
        "failures": dict(sorted(failed.items())),
        "failure_reasons": dict(Counter(_reason_kind(v) for v in failed.values()).most_common()),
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
