"""Streaming torch datasets over a built dataset, safe with ``DataLoader`` workers.

``SceneDataset``: one item per scene (optionally a fixed-size sample of the scene's point cloud).
``ObjectDataset``: one item per detected object, with its box, class, every stored field of its
grasps (and optionally a fixed-size sample of its points). Nothing is loaded up front: the index
comes from ``manifest.json``; each process (each ``DataLoader`` worker) opens its own read-only
h5py handles on first use, so no handle crosses a fork. Frames (metres): stored grasp poses are
``cam_from_grasp`` (OpenCV camera frame), boxes are in the table frame; the loaders hand grasps
and points out in the frame the caller names (``FRAMES``: ``camera``, ``table``, or ``object``:
the object's box frame, origin its centre, axes the columns of ``box_R``).

Randomness (point samples, grasp order) comes from ``seed``, the epoch (``set_epoch``, as torch's
``DistributedSampler``; a ``DataLoader`` with ``persistent_workers=False``, the default, hands
each epoch's workers the dataset as it is then) and the item index: the same three give the same
item in any worker, a new epoch a new sample.

With ``verify`` (the default) nothing damaged is served. ``SceneDataset`` checks every array it
serves against that array's crc32 (stored on each dataset at build time; the cheap check: it
costs one crc32 pass over the bytes read, measured in ``benchmarks/bench_dataset.py``); for
layout 1.0 datasets, without those checksums, it checks the scene's sha256. ``ObjectDataset``
checks the whole scene's sha256 (every array and attribute, ``DatasetReader.scene``) when it
first reads a scene in a process (it keeps what it read for later items and epochs). A damaged or unreadable scene raises
``DatasetError`` naming the shard file and the scene (every h5py and OS error is turned into
it), with or without ``verify``; a scene is served only with every dataset the layout requires
among those asked for (``schemas/dataset/hdf5.v1.json``: a damaged name is a missing dataset).
``gg-data validate`` checks everything.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from goalgrasp_data.dataset.reader import DatasetReader
from goalgrasp_data.dataset.record import layout_spec
from goalgrasp_data.dataset.store import (READ_ERRORS, REBUILD_HINT, ChecksumMismatch, DatasetError, layout_problems,
                                          read_datasets)
from goalgrasp_data.errors import ConfigError

SCENE_FIELDS = ("camera/K", "camera/table_from_cam", "rgb", "depth", "objects/class_id", "objects/confidence",
                "objects/box_center", "objects/box_size", "objects/box_R", "objects/grasp_offsets",
                "grasps/pose", "grasps/width", "grasps/depth", "grasps/score", "grasps/filter_bits")
GRASP_FIELDS = ("pose", "width", "depth", "score", "stability", "d1", "d2", "filter_bits", "kind")
FRAMES = ("camera", "table", "object")
#: scene arrays ObjectDataset keeps per scene in each process (everything but the images)
def _scene_small_fields() -> tuple[str, ...]:
    """Every dataset of the layout but the images: what ``ObjectDataset`` reads of a scene."""
    return tuple(n for n in layout_spec()["datasets"] if n not in ("rgb", "depth", "instance_mask"))


def _check_frame(name: str, frame: str, allowed=FRAMES):
    if frame not in allowed:
        raise ConfigError(f"{name}: {frame!r} is not a frame the loader serves; one of {list(allowed)}")


def _to_frame(poses_cam: np.ndarray, frame: str, table_from_cam: np.ndarray, box_c=None, box_R=None) -> np.ndarray:
    """(n, 4, 4) float32 ``<frame>_from_grasp`` of (n, 4, 4) ``cam_from_grasp`` poses (metres):
    ``camera`` as stored, ``table`` through ``table_from_cam``, ``object`` through the inverse of
    ``table_from_box`` (box centre ``box_c`` (n, 3) or (3,), axes ``box_R`` (n, 3, 3) or (3, 3),
    table frame)."""
    if frame == "camera":
        return poses_cam
    T = np.asarray(table_from_cam, np.float64)
    out = T @ poses_cam.astype(np.float64)
    if frame == "object":
        Rt = np.swapaxes(np.asarray(box_R, np.float64), -1, -2)           # box_from_table rotation
        c = np.asarray(box_c, np.float64)
        rot = Rt @ out[..., :3, :3]
        t = (Rt @ (out[..., :3, 3] - c)[..., None])[..., 0]
        out = out.copy()
        out[..., :3, :3] = rot
        out[..., :3, 3] = t
    return out.astype(np.float32)


def _points_to_frame(pts_table: np.ndarray, frame: str, table_from_cam: np.ndarray, box_c=None,
                     box_R=None) -> np.ndarray:
    """(n, 3) float32 points in ``frame`` of (n, 3) table-frame points (metres)."""
    p = np.asarray(pts_table, np.float64)
    if frame == "camera":
        T = np.asarray(table_from_cam, np.float64)
        p = (p - T[:3, 3]) @ T[:3, :3]
    elif frame == "object":
        p = (p - np.asarray(box_c, np.float64)) @ np.asarray(box_R, np.float64)
    return p.astype(np.float32)


def _sample(rng, pts: np.ndarray, n: int) -> np.ndarray:
    """``n`` rows of ``pts`` drawn with ``rng`` (with replacement only when there are fewer);
    zeros when there are none."""
    if len(pts) == 0:
        return np.zeros((n, 3), np.float32)
    return pts[rng.choice(len(pts), n, replace=len(pts) < n)]


class _Base(torch.utils.data.Dataset):
    def __init__(self, root, split: str | tuple[str, ...] | None = None, verify: bool = True):
        self.root = root
        self.verify = verify
        idx = DatasetReader(root)                      # the manifest only; closed at once
        splits = (split,) if isinstance(split, str) else split
        sc = idx.manifest["scenes"]
        self.scene_ids = [s for s in idx.scene_ids if splits is None or sc[s].get("split") in splits]
        self._objects_per_scene = [int(sc[s].get("objects", 0)) for s in self.scene_ids]
        idx.close()
        self._reader = None
        self._pid = None
        self._verified: set[str] = set()
        self.epoch = 0

    def set_epoch(self, epoch: int):
        """Draw the point samples and grasp orders of epoch ``epoch`` (call before each epoch)."""
        self.epoch = int(epoch)

    @property
    def reader(self) -> DatasetReader:
        if self._reader is None or self._pid != os.getpid():   # first use in this process
            self._reader = DatasetReader(self.root)
            self._pid = os.getpid()
            self._verified = set()
        return self._reader

    def _check_once(self, sid: str):
        """Verify scene ``sid`` against its hash the first time this process touches it."""
        if self.verify and sid not in self._verified:
            self.reader.scene(sid, verify=True)
            self._verified.add(sid)

    def _check_fields(self, g, sid: str, names, out: dict):
        """``DatasetError`` when a dataset asked for is missing and the layout requires it, or is
        missing while the scene holds a dataset the layout does not know (a damaged name); an
        optional dataset the scene never had is left out."""
        missing = [n for n in names if n not in out]
        if not missing:
            return
        spec = layout_spec()["datasets"]
        bad = [f"{n}: missing" for n in missing if not spec[n].get("optional")]
        if not bad:                                   # only optional ones: were they there under another name?
            import h5py

            have = []
            g.visititems(lambda name, obj: have.append(name) if isinstance(obj, h5py.Dataset) else None)
            bad = [p for p in layout_problems(have) if not p.endswith(": missing")]
        if bad:
            raise DatasetError(f"{self.reader.where(sid)}: damaged ({'; '.join(bad[:3])}); {REBUILD_HINT}")

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_reader"] = None
        d["_verified"] = set()
        for k in ("_scenes", "_points_cache"):
            if k in d:
                d[k] = type(d[k])()
        d["_points_bytes"] = 0
        d.pop("_last_points", None)
        return d


class SceneDataset(_Base):
    """Items: dict of tensors for ``fields`` (dataset paths of the layout, default
    ``SCENE_FIELDS``; missing optional ones are left out) plus ``scene_id`` (str).
    ``accepted_only`` drops rejected candidates and fixes ``objects/grasp_offsets``.
    ``grasp_frame`` (``FRAMES``): ``grasps/pose`` as stored (``camera``), ``table_from_grasp``
    (``table``) or ``box_from_grasp`` of each grasp's own object (``object``).

    ``points`` > 0 adds ``points`` (``points``, 3) float32: the scene's point cloud (every depth
    pixel with a reading, back-projected) in ``points_frame`` (``camera``: OpenCV camera frame, or
    ``table``: z up, z = 0 on the table), metres, ``points`` of them drawn with a seed of
    (``seed``, epoch, index), with replacement only when fewer remain. ``table_margin_m`` removes
    the table first: points less than that high above the table plane (table frame z) go."""

    def __init__(self, root, split=None, fields=SCENE_FIELDS, accepted_only: bool = False, verify: bool = True,
                 points: int = 0, points_frame: str = "table", table_margin_m: float | None = None,
                 grasp_frame: str = "camera", seed: int = 0):
        spec = layout_spec()["datasets"]
        unknown = [f for f in fields if f not in spec]
        if unknown:
            raise ConfigError(f"fields: {unknown[:5]} are not datasets of the layout (schemas/dataset/README.md); "
                              f"e.g. {list(SCENE_FIELDS[:4])}")
        _check_frame("points_frame", points_frame, ("camera", "table"))
        _check_frame("grasp_frame", grasp_frame)
        if int(points) < 0:
            raise ConfigError(f"points: {points} must be >= 0")
        super().__init__(root, split, verify)
        self.fields = tuple(fields)
        self.accepted_only = accepted_only
        self.points = int(points)
        self.points_frame = points_frame
        self.table_margin_m = table_margin_m
        self.grasp_frame = grasp_frame
        self.seed = seed

    def __len__(self):
        return len(self.scene_ids)

    def __getitem__(self, i):
        sid = self.scene_ids[i]
        extra = (("grasps/filter_bits",) if self.accepted_only else ())
        if self.points:
            extra += ("depth", "camera/K", "camera/table_from_cam")
        if self.grasp_frame != "camera" and "grasps/pose" in self.fields:
            extra += ("camera/table_from_cam",) + (("objects/box_center", "objects/box_R", "objects/grasp_offsets")
                                                   if self.grasp_frame == "object" else ())
        names = tuple(dict.fromkeys(tuple(self.fields) + extra))
        try:
            g = self.reader.group(sid)
            out = read_datasets(g, names, check=self.verify)
            if out is None:                     # layout 1.0: no per-array checksums, the scene hash
                _, arrays = self.reader.scene(sid, verify=True)
                out = {f: arrays[f] for f in names if f in arrays}
            self._check_fields(g, sid, names, out)
        except ChecksumMismatch as e:
            raise DatasetError(f"{self.reader.where(sid)}: {e} (data changed on disk); {REBUILD_HINT}") from None
        except READ_ERRORS as e:
            raise DatasetError(f"{self.reader.where(sid)}: unreadable ({type(e).__name__}: {e}); "
                               f"{REBUILD_HINT}") from None
        if self.points:
            out["points"] = self._scene_points(out, i)
        if self.grasp_frame != "camera" and "grasps/pose" in out:
            T = out["camera/table_from_cam"]
            if self.grasp_frame == "object":
                owner = np.repeat(np.arange(len(out["objects/box_center"])), np.diff(out["objects/grasp_offsets"]))
                out["grasps/pose"] = _to_frame(out["grasps/pose"], "object", T, out["objects/box_center"][owner],
                                               out["objects/box_R"][owner])
            else:
                out["grasps/pose"] = _to_frame(out["grasps/pose"], "table", T)
        for f in extra:                            # read for the above only
            if f not in self.fields and f in out and f != "grasps/filter_bits":
                del out[f]
        fb = out.pop("grasps/filter_bits") if self.accepted_only and "grasps/filter_bits" not in self.fields \
            else out.get("grasps/filter_bits")
        if self.accepted_only:
            keep = fb == 0
            for f in [f for f in out if f.startswith("grasps/")]:
                out[f] = out[f][keep]
            if "objects/grasp_offsets" in out:
                c = np.concatenate([[0], np.cumsum(keep)])
                out["objects/grasp_offsets"] = c[out["objects/grasp_offsets"]]
        item = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in out.items() if v.dtype.kind != "S"}
        item["scene_id"] = sid
        return item

    def _scene_points(self, out: dict, i: int) -> np.ndarray:
        """The scene point cloud sample of item ``i`` (see the class docstring)."""
        from goalgrasp_data.geometry.pointcloud import backproject
        from goalgrasp_data.geometry.transforms import transform_points

        if "depth" not in out:
            raise DatasetError(f"{self.reader.where(self.scene_ids[i])}: points asked for, but the scene stores no "
                               "depth (store.images: false)")
        pts, _ = backproject(out["depth"], out["camera/K"], stride=1)
        T = out["camera/table_from_cam"]
        if self.table_margin_m is not None or self.points_frame == "table":
            tab = transform_points(T, pts)
            if self.table_margin_m is not None:
                keep = tab[:, 2] >= float(self.table_margin_m)
                tab, pts = tab[keep], pts[keep]
            if self.points_frame == "table":
                pts = tab
        rng = np.random.default_rng([self.seed, self.epoch, i])
        return _sample(rng, pts, self.points).astype(np.float32)

class ObjectDataset(_Base):
    """Items (one per detected object): ``class_id`` (-1 for an ``unknown:<shape_class>`` object,
    which no catalogue class explains), ``confidence``, ``box_center`` / ``box_size``
    (3,) / ``box_R`` (3, 3) (table frame, m), ``table_from_cam`` (4, 4), ``scene_id`` /
    ``object_index``, and its grasps (accepted only unless ``accepted_only=False``):

    * ``grasps/<f>`` for every grasp dataset the scene stores: ``GRASP_FIELDS`` (pose, width, depth,
      score, stability, d1, d2, filter_bits, kind) and, where stored, ``grasps/quality/*``
      (success, min_mu, collision, contact_both, gt_stability, ...) and ``grasps/sim/outcome``;
      ``quality/success`` too, as before; ``grasp_fields`` (names under ``grasps/``, e.g.
      ``("pose", "width", "quality/success")``) serves only those (fewer tensors per batch);
    * ``grasps/pose`` is ``<grasp_frame>_from_grasp`` (``FRAMES``: ``camera`` as stored, ``table``,
      or ``object``: the box frame, origin its centre, axes ``box_R``'s columns), metres;
    * order: shuffled with a seed of (``seed``, epoch, index), unless ``sort=True``: then by
      score, best first (ties in stored order), the only order before (undocumented then: a model
      that breaks ties by position learned the heuristic's ranking). ``max_grasps`` keeps the
      first ``max_grasps`` of that order: a random subset, or with ``sort`` the best.

    ``points`` > 0 adds ``points`` (``points``, 3) float32: the object's points in ``points_frame``
    (``table``, ``camera`` or ``object``, metres), drawn anew each epoch (seed of (``seed``,
    epoch, index)) from the depth pixels whose points fall in its box (5 mm margin), with
    replacement only when fewer remain; ``table_margin_m`` drops those less than that high above
    the table plane first (the table under the object, inside the box's margin).

    Each process reads a scene once (with ``verify``, the whole scene, checked against its sha256:
    a damaged scene is never served, whatever of it an item uses; without, only what items use)
    and keeps its small arrays (``scene_cache`` scenes, least recently used out) and its objects' points (up to
    ``points_cache_mb``) for later items and epochs, so a later item costs no HDF5 read and no
    image decompression."""

    def __init__(self, root, split=None, accepted_only: bool = True, max_grasps: int | None = None,
                 points: int = 0, seed: int = 0, verify: bool = True, grasp_frame: str = "camera",
                 points_frame: str = "table", sort: bool = False, table_margin_m: float | None = None,
                 scene_cache: int = 256, points_cache_mb: float = 256.0, grasp_fields=None):
        _check_frame("grasp_frame", grasp_frame)
        _check_frame("points_frame", points_frame)
        if int(points) < 0:
            raise ConfigError(f"points: {points} must be >= 0")
        if max_grasps is not None and int(max_grasps) < 0:
            raise ConfigError(f"max_grasps: {max_grasps} must be >= 0 or None")
        super().__init__(root, split, verify)
        counts = np.array(self._objects_per_scene, np.int64)
        self._scene_of = np.repeat(np.arange(len(counts)), counts)
        self._first = np.concatenate([[0], np.cumsum(counts)])
        self.accepted_only = accepted_only
        self.max_grasps = max_grasps
        self.points = int(points)
        self.seed = seed
        self.grasp_frame = grasp_frame
        self.points_frame = points_frame
        self.sort = bool(sort)
        self.table_margin_m = table_margin_m
        if grasp_fields is not None:
            spec = layout_spec()["datasets"]
            bad = [f for f in grasp_fields if f"grasps/{f}" not in spec]
            if bad:
                raise ConfigError(f"grasp_fields: {bad[:5]} are not grasp datasets of the layout "
                                  f"(schemas/dataset/README.md); e.g. {list(GRASP_FIELDS[:4])}")
        self.grasp_fields = None if grasp_fields is None else tuple(grasp_fields)
        self.scene_cache = int(scene_cache)
        self.points_cache_mb = float(points_cache_mb)
        from collections import OrderedDict

        self._scenes: OrderedDict = OrderedDict()
        self._points_cache: dict = {}
        self._points_bytes = 0

    def __len__(self):
        return int(self._first[-1])

    def __getitem__(self, i):
        s = int(self._scene_of[i])
        j = int(i - self._first[s])
        sid = self.scene_ids[s]
        try:
            return self._item(i, j, sid)
        except (*READ_ERRORS, IndexError) as e:
            raise DatasetError(f"{self.reader.where(sid)}: object {j} unreadable ({type(e).__name__}: {e}); "
                               f"{REBUILD_HINT}") from None

    def _scene(self, sid: str) -> dict:
        """The scene's arrays but the images (and its objects' points when ``points``), read once
        per process; with ``verify`` the whole scene is checked against its sha256 on that read."""
        a = self._scenes.get(sid)
        if a is not None:
            self._scenes.move_to_end(sid)
            return a
        if self.verify:                      # the whole scene against its sha256, once per process
            _, full = self.reader.scene(sid, verify=True)
            self._verified.add(sid)
        else:
            names = _scene_small_fields() + (("depth",) if self.points else ())
            g = self.reader.group(sid)
            full = read_datasets(g, names)
            self._check_fields(g, sid, names, full)
        a = {k: v for k, v in full.items() if k not in ("rgb", "depth", "instance_mask")}
        if self.points and (sid, 0) not in self._points_cache:
            self._cache_points(sid, full)
        self._scenes[sid] = a
        while len(self._scenes) > max(self.scene_cache, 1):
            self._scenes.popitem(last=False)
        return a

    def _cache_points(self, sid: str, a: dict):
        """Table-frame points (float32) of every object of the scene, from one depth image: kept
        while the cache has room, else only until the scene's next object is served."""
        from goalgrasp_data.geometry.box3d import points_in_boxes

        if "depth" not in a:
            raise DatasetError(f"{self.reader.where(sid)}: points asked for, but the scene stores no depth "
                               "(store.images: false)")
        K, T = a["camera/K"], a["camera/table_from_cam"]
        per = {}
        for j in range(len(a["objects/box_center"])):
            c, sz, R = (a[f"objects/box_{k}"][j:j + 1] for k in ("center", "size", "R"))
            pts = _box_window_points(a["depth"], K, T, c[0], sz[0], R[0], margin=0.005)
            pts = pts[points_in_boxes(pts, c, sz, R, margin=0.005)[:, 0]]
            if self.table_margin_m is not None:
                pts = pts[pts[:, 2] >= float(self.table_margin_m)]
            per[(sid, j)] = pts.astype(np.float32)
        nbytes = sum(x.nbytes for x in per.values())
        if self._points_bytes + nbytes <= self.points_cache_mb * 1e6:
            self._points_cache.update(per)
            self._points_bytes += nbytes
        self._last_points = per

    def _object_points(self, sid: str, j: int) -> np.ndarray:
        pts = self._points_cache.get((sid, j))
        if pts is None:
            last = getattr(self, "_last_points", {})
            if (sid, j) not in last:           # not kept (the cache is full): read the depth again
                self._cache_points(sid, self.reader.scene(sid, verify=self.verify)[1])
                last = self._last_points
            pts = last[(sid, j)]
        return pts

    def _item(self, i: int, j: int, sid: str) -> dict:
        a = self._scene(sid)
        off = a["objects/grasp_offsets"][j:j + 2]
        sl = slice(int(off[0]), int(off[1]))
        fb = a["grasps/filter_bits"][sl]
        keep = np.flatnonzero(fb == 0) if self.accepted_only else np.arange(len(fb))
        if self.sort:
            order = np.argsort(-a["grasps/score"][sl][keep], kind="stable")
        else:
            order = np.random.default_rng([self.seed, self.epoch, i, 1]).permutation(len(keep))
        if self.max_grasps is not None:
            order = order[:int(self.max_grasps)]
        sel = keep[order]
        T = a["camera/table_from_cam"]
        c, R = a["objects/box_center"][j], a["objects/box_R"][j]
        item = {
            "class_id": torch.tensor(int(a["objects/class_id"][j])),
            "confidence": torch.tensor(float(a["objects/confidence"][j])),
            "box_center": torch.from_numpy(np.array(c)),
            "box_size": torch.from_numpy(np.array(a["objects/box_size"][j])),
            "box_R": torch.from_numpy(np.array(R)),
            "table_from_cam": torch.from_numpy(np.array(T)),
            "scene_id": sid, "object_index": j,
        }
        want = None if self.grasp_fields is None else {f"grasps/{f}" for f in self.grasp_fields}
        for name, x in a.items():
            if name.startswith("grasps/") and (want is None or name in want):
                v = x[sl][sel]
                if name == "grasps/pose":
                    v = _to_frame(v, self.grasp_frame, T, c, R)
                item[name] = torch.from_numpy(np.ascontiguousarray(v))
        if "grasps/quality/success" in item:
            item["quality/success"] = item["grasps/quality/success"]
        if self.points:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            pts = _sample(rng, self._object_points(sid, j), self.points)
            item["points"] = torch.from_numpy(_points_to_frame(pts, self.points_frame, T, c, R))
        return item


class SceneAffineBatches(torch.utils.data.Sampler):
    """Batches of ``ObjectDataset`` items for a ``DataLoader(batch_sampler=...)`` with
    ``num_workers`` workers, each batch drawn from the scenes of one worker: scene ``s`` belongs to
    worker ``s % num_workers`` (its position in ``dataset.scene_ids``), batch ``k`` to worker
    ``k % num_workers``. torch hands batches to its workers in turn, so each worker reads (and
    caches) only its own scenes: with persistent workers every later epoch is served from the
    workers' caches. Within a worker's scenes the objects are shuffled each epoch (seed of
    ``seed`` and ``set_epoch``); every object is in exactly one batch per epoch. Only the speed
    depends on torch's dispatch order; the items do not."""

    def __init__(self, dataset: "ObjectDataset", batch_size: int, num_workers: int, seed: int = 0,
                 drop_last: bool = False):
        if int(batch_size) < 1:
            raise ConfigError(f"batch_size: {batch_size} must be >= 1")
        self.scene_of = np.asarray(dataset._scene_of)
        self.batch_size = int(batch_size)
        self.workers = max(int(num_workers), 1)
        self.seed = seed
        self.drop_last = drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int):
        self.epoch = int(epoch)

    def _per_worker(self) -> list[list[np.ndarray]]:
        rng = np.random.default_rng([self.seed, self.epoch, 2])
        out = []
        for w in range(self.workers):
            idx = rng.permutation(np.flatnonzero(self.scene_of % self.workers == w))
            cuts = range(0, len(idx), self.batch_size)
            b = [idx[c:c + self.batch_size] for c in cuts]
            out.append([x for x in b if len(x) == self.batch_size or not self.drop_last])
        return out

    def __iter__(self):
        per = self._per_worker()
        for k in range(max((len(b) for b in per), default=0)):
            for w in range(self.workers):           # batch k * workers + w goes to worker w
                if k < len(per[w]):                 # (once one worker is out of batches, the
                    yield per[w][k].tolist()        # others' last few go to whichever is next)

    def __len__(self):
        return sum(len(b) for b in self._per_worker())


def _box_window_points(depth, K: np.ndarray, table_from_cam: np.ndarray, center: np.ndarray, size: np.ndarray,
                       R: np.ndarray, margin: float) -> np.ndarray:
    """Table-frame points (n, 3), metres, of the depth pixels inside the image rectangle that the
    box (table frame: ``center`` (3,), ``size`` (3,) grown by ``margin`` on every side, axes
    ``R`` (3, 3)) projects into; the whole frame when a corner is behind the camera. ``depth``
    is an (H, W) array or HDF5 dataset (z-depth, metres); only the window is read."""
    from goalgrasp_data.geometry.box3d import box_corners
    from goalgrasp_data.geometry.pointcloud import backproject, project_points
    from goalgrasp_data.geometry.transforms import invert_rigid, transform_points

    H, W = depth.shape
    corners_cam = transform_points(invert_rigid(table_from_cam),
                                   box_corners(center[None], (np.asarray(size) + 2 * margin)[None], R[None])[0])
    u0, v0, u1, v1 = 0, 0, W, H
    if np.all(corners_cam[:, 2] > 1e-6):
        uv, _ = project_points(corners_cam, K)
        u0, v0 = np.clip(np.floor(uv.min(0)).astype(int) - 1, 0, [W, H])
        u1, v1 = np.clip(np.ceil(uv.max(0)).astype(int) + 2, 0, [W, H])
    if u1 <= u0 or v1 <= v0:
        return np.zeros((0, 3))
    Kw = np.array(K, dtype=np.float64)
    Kw[0, 2] -= u0
    Kw[1, 2] -= v0
    pts, _ = backproject(np.asarray(depth[v0:v1, u0:u1]), Kw, stride=1)
    return transform_points(table_from_cam, pts)


def collate_ragged(batch: list[dict]) -> dict:
    """Stack what has one shape across the batch; keep the rest (ragged grasps, ids) as lists.
    The tensors of a ragged list are views into one tensor per key: a ``DataLoader`` worker then
    hands the batch over in one shared-memory block per key, not one per object and field (which
    cost more than reading the items)."""
    out = {}
    for k in batch[0]:
        vals = [b[k] for b in batch]
        if isinstance(vals[0], torch.Tensor) and all(v.shape == vals[0].shape for v in vals):
            out[k] = torch.stack(vals)
        elif isinstance(vals[0], torch.Tensor) and all(isinstance(v, torch.Tensor) and v.dim() >= 1 and
                                                       v.shape[1:] == vals[0].shape[1:] and v.dtype == vals[0].dtype
                                                       for v in vals):
            out[k] = list(torch.split(torch.cat(vals), [len(v) for v in vals]))
        else:
            out[k] = vals
    return out
