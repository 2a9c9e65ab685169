"""Exporters. GraspNet-1Billion first: per view, ``<scene>/<camera>/0000.npy`` of (n, 17) rows
``[score, width, height, depth, R (9, row-major), t (3), object_id]`` in the camera frame (metres),
the array graspnetAPI's ``GraspGroup().from_npy`` loads; ``rgb/0000.png``, ``depth/0000.png``
(uint16 millimetres, as GraspNet's) and ``camK.npy`` beside it. ``object_id`` is the class id
(the index into ``categories.json``), since GraspNet's object ids name object models. An
``unknown:<shape_class>`` object (a box RCV fitted to points no class explains; class id -1)
keeps its grasps, under object id -1: ``unknown_categories.json`` says so, with the unknown
categories and shape classes of the objects exported (``{"object_id": -1, "categories": {}}``
when there are none). GraspNet's own evaluation loads an object model per id and has none for
-1: drop rows with ``object_id == -1`` before it.

Each scene is checked against its content hash before anything of it is written; a damaged
or unreadable one is skipped and reported (file and scene), and the others are exported. The
output folder is locked (``store.DatasetLock``) while the export writes it. Every path written
is resolved and checked to lie inside ``out`` (scene ids are checked when the manifest is read,
``store.SCENE_ID``; this is the second check).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from goalgrasp_data.dataset.reader import DatasetReader
from goalgrasp_data.dataset.record import UNKNOWN_CLASS_ID
from goalgrasp_data.dataset.store import REBUILD_HINT, DatasetError, DatasetLock, atomic_write_bytes, is_scene_id
from goalgrasp_data.errors import ConfigError


def inside(out: Path, *parts: str) -> Path:
    """``out / parts...``, refused (``DatasetError``) unless it resolves to a path inside ``out``
    (a scene id such as ``../../x`` would name a folder outside)."""
    root = out.resolve()
    p = root.joinpath(*parts).resolve()
    if p == root or not p.is_relative_to(root):
        raise DatasetError(f"{'/'.join(parts)!r}: would be written outside --out {out}; not written")
    return p


def graspnet_rows(arrays: dict[str, np.ndarray], height_m: float, rejected: bool = False) -> np.ndarray:
    """(n, 17) float64 GraspNet rows of one scene's grasps (accepted only unless ``rejected``),
    best score first. Poses are ``cam_from_grasp`` (X approach, Y closing), metres."""
    P = arrays["grasps/pose"].astype(np.float64)
    keep = np.ones(len(P), bool) if rejected else arrays["grasps/filter_bits"] == 0
    off = arrays["objects/grasp_offsets"]
    cls = np.repeat(arrays["objects/class_id"], np.diff(off)).astype(np.float64)
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(-arrays["grasps/score"][idx], kind="stable")]
    n = len(idx)
    rows = np.zeros((n, 17), np.float64)
    rows[:, 0] = arrays["grasps/score"][idx]
    rows[:, 1] = arrays["grasps/width"][idx]
    rows[:, 2] = height_m
    rows[:, 3] = arrays["grasps/depth"][idx]
    rows[:, 4:13] = P[idx, :3, :3].reshape(n, 9)
    rows[:, 13:16] = P[idx, :3, 3]
    rows[:, 16] = cls[idx]
    return rows


def _npy_bytes(a: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _png_bytes(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def export_graspnet(dataset: str | Path, out: str | Path, camera: str = "kinect", rejected: bool = False,
                    split: str | None = None, progress: bool = True) -> dict:
    """Write the GraspNet layout for every scene (of ``split``). Returns counts and
    ``damaged``: {scene id: why} of the scenes skipped because they failed their hash or could
    not be read. Raises ``DatasetError`` while another process writes ``out``."""
    from tqdm import tqdm

    r = DatasetReader(dataset)
    out = Path(out)
    if not camera.replace("_", "").isalnum():
        raise ConfigError(f"--camera {camera!r}: use a plain folder name such as kinect")
    out.mkdir(parents=True, exist_ok=True)
    with DatasetLock(out, "gg-data export graspnet"):
        try:
            height = float(json.loads(r.root_attrs.get("gripper", "{}")).get("height_m", 0.02))
        except (ValueError, TypeError, AttributeError) as e:
            raise DatasetError(f"{dataset}: root attribute gripper is damaged ({e}); {REBUILD_HINT}") from None
        atomic_write_bytes(out / "categories.json", json.dumps(r.categories(), indent=1).encode())
        n_scenes = n_grasps = 0
        unknown: dict[str, str] = {}                    # unknown:<shape_class> -> shape class, exported
        damaged: dict[str, str] = {}
        bar = tqdm(total=len(r.scene_ids), desc="export graspnet", unit="scene", disable=not progress)
        for sid, attrs, a in r.scenes(problems=damaged):
            bar.update(1)
            if split is not None and attrs.get("split") != split:
                continue
            if not is_scene_id(sid):                    # the reader checked it; never write outside out
                damaged[sid] = f"{sid!r}: not a scene id; not exported"
                continue
            try:
                d = inside(out, sid, camera)
            except DatasetError as e:
                damaged[sid] = str(e)
                continue
            for sub in ("", "rgb", "depth"):
                (d / sub).mkdir(parents=True, exist_ok=True)
            rows = graspnet_rows(a, height, rejected)
            for j in np.flatnonzero(a["objects/class_id"] == UNKNOWN_CLASS_ID):
                unknown[a["objects/category"][j].decode("utf-8", "replace")] = \
                    a["objects/shape_class"][j].decode("utf-8", "replace")
            atomic_write_bytes(d / "0000.npy", _npy_bytes(rows))
            atomic_write_bytes(d / "camK.npy", _npy_bytes(a["camera/K"]))
            if "rgb" in a:
                atomic_write_bytes(d / "rgb" / "0000.png", _png_bytes(a["rgb"][:, :, ::-1]))
            if "depth" in a:
                mm = np.clip(np.round(a["depth"] * 1000.0), 0, 65535).astype(np.uint16)
                atomic_write_bytes(d / "depth" / "0000.png", _png_bytes(mm))
            n_scenes += 1
            n_grasps += len(rows)
        bar.close()
        atomic_write_bytes(out / "unknown_categories.json", json.dumps(
            {"object_id": UNKNOWN_CLASS_ID, "categories": dict(sorted(unknown.items()))}, indent=1).encode())
    r.close()
    return {"scenes": n_scenes, "grasps": n_grasps, "damaged": damaged}
