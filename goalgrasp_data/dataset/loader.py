"""Streaming torch datasets over a built dataset, safe with ``DataLoader`` workers.

``SceneDataset``: one item per scene. ``ObjectDataset``: one item per detected object, with its
box, class and grasps (and optionally a fixed-size sample of its points). Nothing is loaded up
front: the index comes from ``manifest.json``; each process (each ``DataLoader`` worker) opens
its own read-only h5py handles on first use, so no handle crosses a fork. Frames: grasp poses
are ``cam_from_grasp`` (OpenCV camera frame), boxes and points are in the table frame, metres.

With ``verify`` (the default) nothing damaged is served. ``SceneDataset`` checks every array it
serves against that array's crc32 (stored on each dataset at build time; the cheap check: it
costs one crc32 pass over the bytes read, measured in ``benchmarks/bench_dataset.py``); for
layout 1.0 datasets, without those checksums, it checks the scene's sha256. ``ObjectDataset``
checks the whole scene's sha256 (every array and attribute, ``DatasetReader.scene``) on the
first item of each scene in each process. A damaged or unreadable scene raises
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
GRASP_FIELDS = ("pose", "width", "depth", "score", "stability", "filter_bits", "kind")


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

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_reader"] = None
        d["_verified"] = set()
        return d


class SceneDataset(_Base):
    """Items: dict of tensors for ``fields`` (dataset paths of the layout, default
    ``SCENE_FIELDS``; missing optional ones are left out) plus ``scene_id`` (str).
    ``accepted_only`` drops rejected candidates and fixes ``objects/grasp_offsets``."""

    def __init__(self, root, split=None, fields=SCENE_FIELDS, accepted_only: bool = False, verify: bool = True):
        spec = layout_spec()["datasets"]
        unknown = [f for f in fields if f not in spec]
        if unknown:
            raise ConfigError(f"fields: {unknown[:5]} are not datasets of the layout (schemas/dataset/README.md); "
                              f"e.g. {list(SCENE_FIELDS[:4])}")
        super().__init__(root, split, verify)
        self.fields = tuple(fields)
        self.accepted_only = accepted_only

    def __len__(self):
        return len(self.scene_ids)

    def __getitem__(self, i):
        sid = self.scene_ids[i]
        names = tuple(self.fields) + (("grasps/filter_bits",) if self.accepted_only else ())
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


class ObjectDataset(_Base):
    """Items (one per detected object): ``class_id`` (-1 for an ``unknown:<shape_class>`` object,
    which no catalogue class explains), ``confidence``, ``box_center`` / ``box_size``
    (3,) / ``box_R`` (3, 3) (table frame, m), ``table_from_cam`` (4, 4), ``grasps/<f>`` for
    ``GRASP_FIELDS`` (accepted only unless ``accepted_only=False``; the ``max_grasps`` best by
    score when given), ``quality/success`` where stored, ``points`` (``points``, 3) object points
    in the table frame sampled from the depth inside the box (when ``points`` > 0), and
    ``scene_id`` / ``object_index``."""

    def __init__(self, root, split=None, accepted_only: bool = True, max_grasps: int | None = None,
                 points: int = 0, seed: int = 0, verify: bool = True):
        super().__init__(root, split, verify)
        counts = np.array(self._objects_per_scene, np.int64)
        self._scene_of = np.repeat(np.arange(len(counts)), counts)
        self._first = np.concatenate([[0], np.cumsum(counts)])
        self.accepted_only = accepted_only
        self.max_grasps = max_grasps
        self.points = int(points)
        self.seed = seed

    def __len__(self):
        return int(self._first[-1])

    def __getitem__(self, i):
        s = int(self._scene_of[i])
        j = int(i - self._first[s])
        sid = self.scene_ids[s]
        self._check_once(sid)
        try:
            return self._item(i, j, sid)
        except (*READ_ERRORS, IndexError) as e:
            raise DatasetError(f"{self.reader.where(sid)}: object {j} unreadable ({type(e).__name__}: {e}); "
                               f"{REBUILD_HINT}") from None

    def _item(self, i: int, j: int, sid: str) -> dict:
        g = self.reader.group(sid)
        off = g["objects/grasp_offsets"][j:j + 2]
        sl = slice(int(off[0]), int(off[1]))
        fb = g["grasps/filter_bits"][sl]
        keep = np.flatnonzero(fb == 0) if self.accepted_only else np.arange(len(fb))
        score = g["grasps/score"][sl][keep]
        order = np.argsort(-score, kind="stable")
        if self.max_grasps is not None:
            order = order[:self.max_grasps]
        sel = keep[order]
        item = {
            "class_id": torch.tensor(int(g["objects/class_id"][j])),
            "confidence": torch.tensor(float(g["objects/confidence"][j])),
            "box_center": torch.from_numpy(g["objects/box_center"][j]),
            "box_size": torch.from_numpy(g["objects/box_size"][j]),
            "box_R": torch.from_numpy(g["objects/box_R"][j]),
            "table_from_cam": torch.from_numpy(g["camera/table_from_cam"][()]),
            "scene_id": sid, "object_index": j,
        }
        for f in GRASP_FIELDS:
            item[f"grasps/{f}"] = torch.from_numpy(g[f"grasps/{f}"][sl][sel])
        if "grasps/quality/success" in g:
            item["quality/success"] = torch.from_numpy(g["grasps/quality/success"][sl][sel])
        if self.points:
            item["points"] = torch.from_numpy(self._points(g, j, i))
        return item

    def _points(self, g, j, i) -> np.ndarray:
        """(``points``, 3) float32 table-frame points (metres) of object ``j``: the depth pixels
        whose points fall in its box (5 mm margin), sampled with a seed of (``seed``, item).
        Only the image window the box projects into is read and back-projected (the points of
        a convex box in front of the camera all lie in its corners' bounding rectangle); the
        points and their order are those of the whole frame's back-projection."""
        from goalgrasp_data.geometry.box3d import points_in_boxes

        c, s, R = (g[f"objects/box_{k}"][j:j + 1] for k in ("center", "size", "R"))
        pts = _box_window_points(g["depth"], g["camera/K"][()], g["camera/table_from_cam"][()], c[0], s[0], R[0],
                                 margin=0.005)
        pts = pts[points_in_boxes(pts, c, s, R, margin=0.005)[:, 0]]
        rng = np.random.default_rng([self.seed, i])
        if len(pts) == 0:
            return np.zeros((self.points, 3), np.float32)
        pick = rng.choice(len(pts), self.points, replace=len(pts) < self.points)
        return pts[pick].astype(np.float32)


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
    """Stack what has one shape across the batch; keep the rest (ragged grasps, ids) as lists."""
    out = {}
    for k in batch[0]:
        vals = [b[k] for b in batch]
        if isinstance(vals[0], torch.Tensor) and all(v.shape == vals[0].shape for v in vals):
            out[k] = torch.stack(vals)
        else:
            out[k] = vals
    return out
