"""Read RGB-D captures in other tools' folder layouts, as they come, into a ``Scene``.

Three layouts (``schemas/capture/README.md``, "Foreign layouts" and "gg-data import"), and
``import_capture`` that writes any of them, or a capture of ours verified, as a capture folder:

* **Open3D Azure Kinect** -- what ``examples/python/reconstruction_system/sensors/
  azure_kinect_mkv_reader.py`` (Open3D) writes from a recorded ``.mkv``::

      folder/intrinsic.json      Open3D PinholeCameraIntrinsic JSON (o3d.io.write_azure_kinect_mkv_metadata):
                                 {"width", "height", "intrinsic_matrix": 9 numbers, COLUMN-major, ...}
      folder/config.json         optional; Open3D reconstruction config ("depth_scale", default 1000)
      folder/color/00000.jpg     colour, 8-bit
      folder/depth/00000.png     uint16 depth in 1/depth_scale m (mm), registered to colour

* **GraspNet-1Billion**, one view of one scene (``graspnetAPI``, ``graspnet-baseline``)::

      scene_XXXX/<camera>/rgb/NNNN.png      colour, 8-bit (camera: "kinect" or "realsense")
      scene_XXXX/<camera>/depth/NNNN.png    uint16 depth in 1/factor_depth m (mm)
      scene_XXXX/<camera>/label/NNNN.png    instance mask: object id + 1, 0 background (optional)
      scene_XXXX/<camera>/meta/NNNN.mat     intrinsic_matrix (3x3), factor_depth, cls_indexes, poses
      scene_XXXX/<camera>/camera_poses.npy  (256, 4, 4): cam0_from_cam of each view
      scene_XXXX/<camera>/cam0_wrt_table.npy (4, 4): table_from_cam0

* **generic**: one colour image, one depth file (uint16 PNG or integer ``.npy`` in 1/depth_scale m,
  mm by default; float32 ``.npy`` / 32-bit ``.tiff`` in metres; ``.exr`` where the installed OpenCV
  reads it), registered to the colour image, and intrinsics (a JSON file or a camK-style 3x3 ``.npy``).

Frames and units, as everywhere in goalgrasp_data: the camera frame is OpenCV's (x right, y down,
z forward); lengths in metres; transforms ``a_from_b`` with ``p_a = a_from_b @ p_b``. Depth is
converted once, here, from the file's integer units to (H, W) float32 z-depth in metres (0 = no
reading). Every bad input raises ``CaptureError`` naming the file and the problem.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import CaptureError
from goalgrasp_data.scene.capture_io import _imread, _read_json, read_depth, read_rgb
from goalgrasp_data.scene.model import Camera, Scene

AZURE_COLOR_EXTS = (".jpg", ".jpeg", ".png")
GRASPNET_CAMERAS = ("kinect", "realsense")
#: what Open3D's sensor metadata JSON holds beside the intrinsics (``MKVMetadata`` of the Azure
#: Kinect recorder, ``t.io.RGBDVideoMetadata`` of the RealSense one): informational only
OPEN3D_METADATA_KEYS = ("serial_number", "color_mode", "depth_mode", "stream_length_usec", "enable_imu",
                        "device_name", "color_format", "depth_format", "fps")


# ----------------------------------------------------------------------------------------------
# helpers

def _frame_sort_key(stem: str):
    """Numeric stems in numeric order (00009 < 00010, also unpadded), then the others by name."""
    return (0, int(stem), stem) if stem.isdigit() else (1, 0, stem)


def _read_json_object(path: Path) -> dict:
    data = _read_json(path, None)
    if not isinstance(data, dict):
        raise CaptureError(path, f"must hold a JSON object, got {type(data).__name__}")
    return data


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _make_camera(path: Path, **kw) -> Camera:
    """Camera(...) with its ValueError (intrinsics that do not fit the image, ...) as CaptureError."""
    try:
        return Camera(**kw)
    except ValueError as e:
        raise CaptureError(path, str(e)) from None


def _check_rgb_size(path: Path, rgb: np.ndarray, width: int, height: int, source: str):
    if rgb.shape[:2] != (height, width):
        raise CaptureError(path, f"image is {rgb.shape[1]}x{rgb.shape[0]} but {source} says "
                                 f"{width}x{height}: intrinsics do not fit the image")


# ----------------------------------------------------------------------------------------------
# Open3D Azure Kinect recorder / mkv reader

def _azure_color_files(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        raise CaptureError(folder, "Azure Kinect capture folder does not exist")
    color_dir = folder / "color"
    if not color_dir.is_dir():
        raise CaptureError(color_dir, "folder is missing: expected color/NNNNN.jpg frames as written by "
                                      "Open3D's azure_kinect_mkv_reader.py")
    files: dict[str, Path] = {}
    for p in color_dir.iterdir():
        if p.is_file() and p.suffix.lower() in AZURE_COLOR_EXTS:
            if p.stem in files:
                raise CaptureError(p, f"frame {p.stem!r} has two colour files ({files[p.stem].name}, {p.name}); "
                                      "keep one")
            files[p.stem] = p
    return files


def list_azure_kinect_frames(folder: str | Path) -> list[str]:
    """Frame names (file stems, e.g. ``"00000"``) of the colour images in ``folder/color``, sorted.

    Numeric stems sort numerically. Raises ``CaptureError`` if the folder or ``color/`` is missing.
    """
    files = _azure_color_files(Path(folder))
    return sorted(files, key=_frame_sort_key)


#: the keys of the recorder's ``intrinsic.json`` (Open3D's PinholeCameraIntrinsic JSON and its
#: sensor metadata); any other is refused by name
AZURE_INTRINSIC_KEYS = ("width", "height", "intrinsic_matrix", "depth_scale", *OPEN3D_METADATA_KEYS)


def _read_azure_intrinsic(path: Path) -> tuple[np.ndarray, int, int, float | None]:
    """(K, width, height, depth_scale or None) from Open3D's PinholeCameraIntrinsic JSON
    (``intrinsic_matrix`` column-major) with its sensor metadata; unknown keys refused."""
    d = _read_json_object(path)
    _refuse_unknown_keys(path, d, AZURE_INTRINSIC_KEYS)
    missing = [k for k in ("width", "height", "intrinsic_matrix") if k not in d]
    if missing:
        raise CaptureError(path, f"missing key(s) {', '.join(missing)}: expected Open3D's PinholeCameraIntrinsic "
                                 "JSON {\"width\", \"height\", \"intrinsic_matrix\": [9 numbers, column-major]}")
    w, h, m = d["width"], d["height"], d["intrinsic_matrix"]
    if not (_is_int(w) and _is_int(h)):
        raise CaptureError(path, f"width and height must be integers, got {w!r} and {h!r}")
    if (not isinstance(m, list) or len(m) != 9
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in m)):
        raise CaptureError(path, f"intrinsic_matrix must be a list of 9 numbers (3x3, column-major), got {m!r}")
    # Open3D writes Eigen's Matrix3d storage order: coeffRef(i), i = 0..8, i.e. column-major.
    K = np.asarray(m, dtype=np.float64).reshape(3, 3, order="F")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise CaptureError(path, f"intrinsic_matrix {m} is not a pinhole matrix in Open3D's column-major order "
                                 f"(read as K = {K.tolist()}, last row must be [0, 0, 1]); if it was written "
                                 "row-major, transpose it")
    scale = _depth_scale_value(path, "depth_scale", d["depth_scale"]) if "depth_scale" in d else None
    return K, w, h, scale


def read_azure_kinect(folder: str | Path, frame: int | str = 0) -> Scene:
    """Read one frame of an Open3D Azure Kinect capture folder into a Scene.

    ``folder`` holds ``intrinsic.json`` (Open3D PinholeCameraIntrinsic JSON, ``intrinsic_matrix``
    nine numbers in column-major order), ``color/NNNNN.jpg`` (or .png) and ``depth/NNNNN.png``
    (uint16, registered to colour), and optionally Open3D's ``config.json`` whose ``depth_scale``
    (units per metre, default 1000 = mm) is used.

    ``frame`` is an index into ``list_azure_kinect_frames(folder)`` (sorted order) or a frame name
    (the file stem, e.g. ``"00012"``; a file name such as ``"00012.jpg"`` is accepted too).

    Returns a Scene: rgb (H, W, 3) uint8 RGB; depth (H, W) float32 z-depth in metres (0 = no
    reading) in the OpenCV camera frame (x right, y down, z forward) of the colour camera;
    camera.K in pixels; ``camera.table_from_cam`` is None (the capture is not calibrated: estimate
    it with ``geometry.estimate_table_from_cam``); no instance mask. Name: ``"<folder>/<frame>"``.
    """
    folder = Path(folder)
    files = _azure_color_files(folder)
    frames = sorted(files, key=_frame_sort_key)
    if not frames:
        raise CaptureError(folder / "color", f"no colour frames ({'/'.join(AZURE_COLOR_EXTS)}) in this folder")
    shown = ", ".join(frames[:10]) + (f", ... ({len(frames)} frames)" if len(frames) > 10 else "")
    if _is_int(frame) or isinstance(frame, np.integer):
        i = int(frame)
        if not 0 <= i < len(frames):
            raise CaptureError(folder / "color", f"frame index {i} is out of range: there are {len(frames)} "
                                                 f"frames (0..{len(frames) - 1}): {shown}")
        stem = frames[i]
    elif isinstance(frame, str):
        stem = frame
        if stem not in files and Path(stem).suffix.lower() in AZURE_COLOR_EXTS:
            stem = Path(stem).stem
        if stem not in files:
            raise CaptureError(folder / "color", f"frame {frame!r} not found; frames are: {shown}")
    else:
        raise CaptureError(folder, f"frame must be an index (int) or a frame name (str), got {frame!r}")

    K, w, h, intr_scale = _read_azure_intrinsic(folder / "intrinsic.json")
    depth_scale = 1000.0 if intr_scale is None else intr_scale
    cfg_path = folder / "config.json"
    if cfg_path.exists():
        cfg = _read_json_object(cfg_path)
        if "depth_scale" in cfg:
            ds = cfg["depth_scale"]
            if isinstance(ds, bool) or not isinstance(ds, (int, float)) or not (math.isfinite(ds) and ds > 0):
                raise CaptureError(cfg_path, f"depth_scale must be a positive number (units per metre), got {ds!r}")
            if intr_scale is not None and float(ds) != intr_scale:
                raise CaptureError(cfg_path, f"depth_scale is {ds:g} but intrinsic.json's is {intr_scale:g}; "
                                             "keep one (or the same in both)")
            depth_scale = float(ds)
    cam = _make_camera(folder / "intrinsic.json", K=K, width=w, height=h, depth_scale=depth_scale)

    rgb_path = files[stem]
    rgb = read_rgb(rgb_path)
    _check_rgb_size(rgb_path, rgb, w, h, "intrinsic.json")
    depth = read_depth(folder / "depth" / f"{stem}.png", cam.depth_scale, (w, h))
    return Scene(rgb=rgb, depth=depth, camera=cam, name=f"{folder.name}/{stem}")


# ----------------------------------------------------------------------------------------------
# GraspNet-1Billion

def _load_npy(path: Path) -> np.ndarray:
    """``safe_read.load_npy``: plain numbers only (no pickle), the size checked from the header
    before anything is allocated."""
    from goalgrasp_data.safe_read import load_npy

    return load_npy(path)


def _nearest_rigid(T: np.ndarray, path: Path, what: str, tol: float = 1e-3) -> np.ndarray:
    """Project a nearly rigid 4x4 (float32 files, estimated poses) onto the exact rigid transform."""
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CaptureError(path, f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise CaptureError(path, f"{what} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) <= 0:
        raise CaptureError(path, f"{what} is not a rigid transform: rotation deviates from orthonormal by "
                                 f"{err:.2e} (det {np.linalg.det(R):+.3f})")
    U, _, Vt = np.linalg.svd(R)
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def _graspnet_table_from_cam(cam_dir: Path, ann_id: int) -> np.ndarray | None:
    poses_path, align_path = cam_dir / "camera_poses.npy", cam_dir / "cam0_wrt_table.npy"
    if not (poses_path.is_file() and align_path.is_file()):
        return None
    poses = _load_npy(poses_path)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise CaptureError(poses_path, f"camera_poses must be (N, 4, 4), got shape {poses.shape}")
    if not 0 <= ann_id < poses.shape[0]:
        raise CaptureError(poses_path, f"has {poses.shape[0]} camera poses, none for ann_id {ann_id}")
    align = _load_npy(align_path)
    if align.shape != (4, 4):
        raise CaptureError(align_path, f"cam0_wrt_table must be 4x4, got shape {align.shape}")
    cam0_from_cam = _nearest_rigid(poses[ann_id].astype(np.float64), poses_path, f"camera_poses[{ann_id}]")
    table_from_cam0 = _nearest_rigid(align.astype(np.float64), align_path, "cam0_wrt_table")
    # graspnetAPI (GraspNet.loadScenePointCloud with align=True, utils.generate_scene_pointcloud):
    #   camera_pose = cam0_wrt_table.dot(camera_poses[annId]); points_table = camera_pose @ points_cam
    return table_from_cam0 @ cam0_from_cam


#: what a GraspNet meta file must hold (graspnetAPI reads both); a few KB per view, so a file
#: beyond META_MAX_BYTES is not one
META_KEYS = ("intrinsic_matrix", "factor_depth")
META_MAX_BYTES = 16 << 20
#: MAT v5 array classes (mxDOUBLE_CLASS .. mxUINT64_CLASS) those two variables may have
META_CLASSES = {6: "double", 7: "single", 8: "int8", 9: "uint8", 10: "int16", 11: "uint16", 12: "int32",
                13: "uint32", 14: "int64", 15: "uint64"}
_MAT_CLASS_NAMES = {1: "cell", 2: "struct", 3: "object", 4: "char", 5: "sparse", 16: "function handle",
                    17: "opaque object", **META_CLASSES}
#: the most bytes one of those two variables takes in a MAT file (a 4x4 double is 200)
META_VAR_MAX_BYTES = 4096
_MI_MATRIX, _MI_COMPRESSED = 14, 15


class _MatError(ValueError):
    pass


def _mat_sub(b: bytes, p: int, e: str) -> tuple[int, bytes, int]:
    """(type, payload, next offset) of the MAT v5 data element at ``p`` of ``b`` (the small
    element format included); ``_MatError`` where ``b`` ends first."""
    import struct

    if p + 8 > len(b):
        raise _MatError("a data element is cut off")
    t, n = struct.unpack(e + "II", b[p:p + 8])
    if t >> 16:                                   # small element: size in the upper half, data in 4 bytes
        return t & 0xFFFF, b[p + 4:p + 4 + (t >> 16)], p + 8
    if p + 8 + n > len(b):
        raise _MatError("a data element is cut off")
    return t, b[p + 8:p + 8 + n], p + 8 + (n + 7) // 8 * 8


def _mat_matrix_head(el: bytes, e: str) -> tuple[str, int, int, tuple[int, ...]]:
    """(name, class code, flags, dims) from the first sub-elements of a miMATRIX element ``el``
    (its tag included); reads only those few bytes."""
    import struct

    t, flags, p = _mat_sub(el, 8, e)
    if t != 6 or len(flags) < 4:
        raise _MatError("an array's flags are malformed")
    f = struct.unpack(e + "I", flags[:4])[0]
    t, dims, p = _mat_sub(el, p, e)
    if t != 5 or len(dims) % 4:
        raise _MatError("an array's dimensions are malformed")
    t, name, p = _mat_sub(el, p, e)
    if t != 1:
        raise _MatError("an array's name is malformed")
    return (name.decode("latin-1"), f & 0xFF, f, tuple(struct.unpack(e + f"{len(dims) // 4}i", dims)))


def _mat_variables(data: bytes, path: Path, wanted: tuple[str, ...]) -> tuple[list[str], bytes]:
    """Walk a MAT v5 file's top-level variables by their headers alone: (every variable's name,
    a MAT file of only the ``wanted`` ones). A compressed variable is inflated only as far as
    its header (its first 512 bytes) unless it is wanted; a wanted one must be a plain numeric
    array (no struct, cell or object, which could hold anything) of at most 16 values and
    ``META_VAR_MAX_BYTES`` bytes, checked before it is inflated. Raises ``CaptureError``."""
    import struct
    import zlib

    if len(data) < 136:
        raise CaptureError(path, f"is {len(data)} bytes, too short for a MATLAB v5 .mat file")
    endian = data[126:128]
    if endian not in (b"IM", b"MI"):
        raise CaptureError(path, "is not a MATLAB v5/v7 .mat file (no MAT header); GraspNet's meta files are "
                                 "v5 .mat files written by scipy.io.savemat or MATLAB's save -v7")
    e = "<" if endian == b"IM" else ">"
    version = struct.unpack(e + "H", data[124:126])[0]
    if version != 0x0100:
        raise CaptureError(path, f"is a MAT file of version {version:#06x} (v7.3 is HDF5); save it as a v5/v7 "
                                 "(save -v7, or scipy.io.savemat)")
    names, keep, p = [], {}, 128
    try:
        while p + 8 <= len(data):
            t, n = struct.unpack(e + "II", data[p:p + 8])
            if t >> 16:                           # a small element at the top level holds no variable
                p += 8
                continue
            body = data[p + 8:p + 8 + n]
            if len(body) < n:
                raise _MatError("the file ends inside a variable")
            nxt = p + 8 + n if t == _MI_COMPRESSED else p + 8 + (n + 7) // 8 * 8
            if t in (_MI_MATRIX, _MI_COMPRESSED):
                z = zlib.decompressobj() if t == _MI_COMPRESSED else None
                head = z.decompress(body, 512) if z else data[p:p + 8 + min(n, 512)]
                if len(head) < 8 or struct.unpack(e + "I", head[:4])[0] != _MI_MATRIX:
                    p = nxt
                    continue
                name, cls, flags, dims = _mat_matrix_head(head, e)
                names.append(name)
                if name in wanted:
                    if name in keep:
                        raise CaptureError(path, f"holds the variable {name} twice")
                    if cls not in META_CLASSES or flags & 0x800:
                        what = "complex" if flags & 0x800 else f"a MATLAB {_MAT_CLASS_NAMES.get(cls, f'class {cls}')}"
                        raise CaptureError(path, f"{name} is {what}, not a real numeric array; intrinsic_matrix "
                                                 "must be a 3x3 double matrix and factor_depth one number")
                    if math.prod(dims) > 16:
                        raise CaptureError(path, f"declares {name} of shape {dims}; intrinsic_matrix is 3x3 and "
                                                 "factor_depth one number")
                    size = 8 + struct.unpack(e + "I", head[4:8])[0]
                    if size > META_VAR_MAX_BYTES:
                        raise CaptureError(path, f"declares {size:,} bytes for {name} (shape {dims}); more than "
                                                 f"{META_VAR_MAX_BYTES} bytes is not a meta file's {name}")
                    el = head
                    while z is not None and len(el) < size and (z.unconsumed_tail or not z.eof):
                        more = z.decompress(z.unconsumed_tail, size - len(el))
                        if not more:
                            break
                        el += more
                    el = el[:size] if z else data[p:p + size]
                    if len(el) < size:
                        raise _MatError(f"{name} is cut off")
                    keep[name] = el + b"\0" * (-len(el) % 8)
            p = nxt
    except zlib.error as err:
        raise CaptureError(path, f"cannot be read as a MATLAB .mat file: a compressed variable is damaged ({err})") from None
    except _MatError as err:
        raise CaptureError(path, f"cannot be read as a MATLAB .mat file: {err}") from None
    header = data[:116] + b"\0" * 8 + data[124:128]
    return names, header + b"".join(keep.values())


def _read_graspnet_meta(path: Path) -> tuple[np.ndarray, float]:
    """(K (3, 3) pixels, factor_depth units per metre) of a GraspNet meta ``.mat``. The file is
    walked by its headers (``_mat_variables``): only ``intrinsic_matrix`` and ``factor_depth``
    are decoded, each a small plain numeric array, checked before it is inflated; scipy.io.loadmat
    is handed a MAT file holding only those two (loadmat reads MATLAB arrays into numpy and runs
    no code; it is never given a struct, cell or object)."""
    import io

    import scipy.io

    from goalgrasp_data.safe_read import read_file_bytes

    data = read_file_bytes(path, META_MAX_BYTES, "meta file")
    names, only = _mat_variables(data, path, META_KEYS)
    missing = [k for k in META_KEYS if k not in names]
    if missing:
        raise CaptureError(path, f"missing key(s) {', '.join(missing)} (has: {', '.join(sorted(names)) or 'none'}); "
                                 "a GraspNet meta file needs intrinsic_matrix (3x3) and factor_depth")
    try:
        meta = scipy.io.loadmat(io.BytesIO(only))
    except Exception as e:  # noqa: BLE001 - scipy raises ValueError, TypeError, OSError, ... on bad files
        raise CaptureError(path, f"cannot be read as a MATLAB .mat file: {type(e).__name__}: {e}") from None
    try:
        K = np.asarray(meta["intrinsic_matrix"], dtype=np.float64)
        factor = np.asarray(meta["factor_depth"], dtype=np.float64).ravel()
    except (TypeError, ValueError, KeyError) as e:
        raise CaptureError(path, f"intrinsic_matrix / factor_depth are not numeric: {e}") from None
    if K.shape != (3, 3):
        raise CaptureError(path, f"intrinsic_matrix must be 3x3, got shape {K.shape}")
    if factor.size != 1 or not (np.isfinite(factor[0]) and factor[0] > 0):
        raise CaptureError(path, f"factor_depth must be one positive number (depth units per metre), "
                                 f"got {factor.tolist()}")
    return K, float(factor[0])


def read_graspnet_view(scene_dir: str | Path, camera: str = "kinect", ann_id: int = 0) -> Scene:
    """Read one view (``ann_id``, 0..255) of a GraspNet-1Billion scene folder into a Scene.

    ``scene_dir`` is ``<graspnet_root>/scenes/scene_XXXX``; files are read from
    ``scene_dir/<camera>/``: ``rgb/NNNN.png``, ``depth/NNNN.png`` (uint16), ``label/NNNN.png``
    (instance mask; optional: without it the Scene has no instance mask), ``meta/NNNN.mat`` (``intrinsic_matrix`` 3x3 and ``factor_depth``, read with
    scipy.io.loadmat) and, when both are present, ``camera_poses.npy`` and ``cam0_wrt_table.npy``.
    ``camK.npy`` is not read: the per-view ``meta`` intrinsics are used (as graspnet-baseline does).

    Returns a Scene in the OpenCV camera frame (x right, y down, z forward) of that camera:
    rgb (H, W, 3) uint8 RGB; depth (H, W) float32 z-depth in metres (file / factor_depth, 0 = no
    reading); camera.K in pixels with ``depth_scale = factor_depth``; instance_mask (H, W) int32
    (None without a label image) with GraspNet's values kept (0 background, k = GraspNet object id k - 1, i.e. the label PNG's
    ``obj_idx + 1``, which is also what ``cls_indexes`` holds). Name: ``"scene_XXXX/<camera>/NNNN"``.

    ``camera.table_from_cam`` (p_table = table_from_cam @ p_cam, metres) is
    ``cam0_wrt_table @ camera_poses[ann_id]`` -- graspnetAPI's ``align=True`` transform: camera_poses[i]
    is cam0_from_cam_i (view i in the first view's frame) and cam0_wrt_table is table_from_cam0.
    Both are projected onto the nearest exact rotation (they are stored as float32). It is None
    when either file is absent.
    """
    scene_dir = Path(scene_dir)
    if camera not in GRASPNET_CAMERAS:
        raise CaptureError(scene_dir, f"camera must be one of {', '.join(GRASPNET_CAMERAS)}, got {camera!r}")
    if not (_is_int(ann_id) or isinstance(ann_id, np.integer)) or int(ann_id) < 0:
        raise CaptureError(scene_dir, f"ann_id must be a non-negative integer, got {ann_id!r}")
    ann_id = int(ann_id)
    if not scene_dir.is_dir():
        raise CaptureError(scene_dir, "GraspNet scene folder does not exist" if not os.path.lexists(scene_dir)
                           else "is not a folder: --from graspnet reads a GraspNet-1Billion scene folder "
                                "(scene_XXXX/<camera>/...) or graspnet-baseline's example folder (color.png, "
                                "depth.png, meta.mat)")
    cam_dir = scene_dir / camera
    if not cam_dir.is_dir():
        raise CaptureError(cam_dir, f"camera folder is missing ({_folder_listing(scene_dir)}); --from graspnet reads "
                                    "a GraspNet-1Billion scene folder (scene_XXXX/kinect/ or realsense/ with rgb/, "
                                    "depth/, meta/) or graspnet-baseline's example folder (color.png, depth.png, "
                                    "meta.mat, optional workspace_mask.png)")
    stem = f"{ann_id:04d}"
    rgb_path = cam_dir / "rgb" / f"{stem}.png"
    if not rgb_path.is_file():
        views = sorted((p.stem for p in (cam_dir / "rgb").glob("*.png")), key=_frame_sort_key) \
            if (cam_dir / "rgb").is_dir() else []
        shown = ", ".join(views[:10]) + (f", ... ({len(views)} views)" if len(views) > 10 else "")
        raise CaptureError(rgb_path, f"view ann_id={ann_id} not found; views present: {shown or 'none'}")

    meta_path = cam_dir / "meta" / f"{stem}.mat"
    K, factor_depth = _read_graspnet_meta(meta_path)
    rgb = read_rgb(rgb_path)
    H, W = rgb.shape[:2]
    table_from_cam = _graspnet_table_from_cam(cam_dir, ann_id)
    cam = _make_camera(meta_path, K=K, width=W, height=H, depth_scale=factor_depth, table_from_cam=table_from_cam)
    depth = read_depth(cam_dir / "depth" / f"{stem}.png", cam.depth_scale, (W, H))

    import cv2

    label_path = cam_dir / "label" / f"{stem}.png"
    if not label_path.exists():       # optional: GraspNet's own example view has no label/
        return Scene(rgb=rgb, depth=depth, camera=cam, name=f"{scene_dir.name}/{camera}/{stem}")
    m = _imread(label_path, cv2.IMREAD_UNCHANGED)
    if m.ndim != 2 or m.dtype not in (np.uint8, np.uint16):
        raise CaptureError(label_path, f"instance label must be a single-channel uint8/uint16 PNG, "
                                       f"got {m.dtype} with shape {m.shape}")
    if m.shape != (H, W):
        raise CaptureError(label_path, f"label is {m.shape[1]}x{m.shape[0]} but the colour image is {W}x{H}")
    return Scene(rgb=rgb, depth=depth, camera=cam, instance_mask=m.astype(np.int32),
                 name=f"{scene_dir.name}/{camera}/{stem}")


# ----------------------------------------------------------------------------------------------
# graspnet-baseline's example view (``doc/example_data``, what its demo.py reads)

#: the files of graspnet-baseline's example layout (``workspace_mask.png`` is optional)
GRASPNET_EXAMPLE_FILES = ("color.png", "depth.png", "meta.mat")
GRASPNET_EXAMPLE_MASK = "workspace_mask.png"


def _folder_listing(folder: Path) -> str:
    """'folders: a, b; files: c, d' (at most 12 names each) for messages."""
    entries = sorted(os.scandir(folder), key=lambda e: e.name)
    dirs = [e.name for e in entries if e.is_dir()]
    files = [e.name for e in entries if not e.is_dir()]
    show = lambda names: (", ".join(names[:12]) + (f", ... ({len(names)})" if len(names) > 12 else "")) or "none"
    return f"folders: {show(dirs)}; files: {show(files)}"


def is_graspnet_example(folder: str | Path) -> bool:
    """Whether ``folder`` is laid out as graspnet-baseline's ``doc/example_data`` (one of its
    files there and no ``kinect/`` or ``realsense/`` camera folder) rather than a GraspNet-1Billion
    scene folder."""
    folder = Path(folder)
    if not folder.is_dir() or any((folder / c).is_dir() for c in GRASPNET_CAMERAS):
        return False
    return any(os.path.lexists(folder / n) for n in (*GRASPNET_EXAMPLE_FILES, GRASPNET_EXAMPLE_MASK))


def read_graspnet_example(folder: str | Path) -> Scene:
    """Read graspnet-baseline's example layout (``doc/example_data``: one view, as its
    ``demo.py`` reads it) into a Scene::

        folder/color.png            colour, 8-bit
        folder/depth.png            uint16 depth in 1/factor_depth m, registered to colour
        folder/meta.mat             intrinsic_matrix (3x3, pixels) and factor_depth (read as for
                                    GraspNet-1Billion: only those two variables, shapes checked first)
        folder/workspace_mask.png   optional: nonzero = the workspace (demo.py keeps only the points
                                    inside it), becomes the Scene's workspace mask

    Returns a Scene in the OpenCV camera frame (x right, y down, z forward): rgb (H, W, 3) uint8;
    depth (H, W) float32 z-depth in metres (0 = no reading); camera.K in pixels with
    ``depth_scale = factor_depth``; ``table_from_cam`` None (estimated later); no instance mask.
    Name: the folder's name.
    """
    from goalgrasp_data.scene.workspace import Workspace, read_mask

    folder = Path(folder)
    if not folder.is_dir():
        raise CaptureError(folder, "graspnet-baseline example folder does not exist")
    missing = [n for n in GRASPNET_EXAMPLE_FILES if not (folder / n).is_file()]
    if missing:
        raise CaptureError(folder / missing[0], f"is missing: graspnet-baseline's example layout (doc/example_data) "
                                                f"is color.png, depth.png, meta.mat and optionally "
                                                f"workspace_mask.png; the folder has {_folder_listing(folder)}")
    meta_path = folder / "meta.mat"
    K, factor_depth = _read_graspnet_meta(meta_path)
    rgb = read_rgb(folder / "color.png")
    H, W = rgb.shape[:2]
    cam = _make_camera(meta_path, K=K, width=W, height=H, depth_scale=factor_depth)
    depth = read_depth(folder / "depth.png", cam.depth_scale, (W, H))
    ws = None
    mask_path = folder / GRASPNET_EXAMPLE_MASK
    if os.path.lexists(mask_path):
        ws = Workspace(mask=read_mask(mask_path, (W, H)), origin=str(mask_path))
    return Scene(rgb=rgb, depth=depth, camera=cam, name=folder.name, workspace=ws)


# ----------------------------------------------------------------------------------------------
# masks given beside any layout (``gg-data import --mask / --workspace-mask``)

def read_instance_mask(path: str | Path, size: tuple[int, int]) -> np.ndarray:
    """An object mask (instance ids per pixel) for a colour image of ``size`` (width, height), as
    (H, W) int32: 0 background, k > 0 the object with id k (``schemas/capture/README.md``,
    ``mask.png``). A single-channel uint8/uint16 PNG, or an integer/bool ``.npy``; values 0..65535.
    Read through ``safe_read`` (size checked from the header first)."""
    import cv2

    from goalgrasp_data.safe_read import load_npy, read_image

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".png", ".npy"):
        raise CaptureError(path, f"object mask must be a single-channel .png (uint8/uint16 ids) or an integer .npy, "
                                 f"got {ext or 'no extension'!r} (a JPEG changes the ids: save a PNG)")
    if not path.is_file():
        raise CaptureError(path, "object mask file is missing" if not os.path.lexists(path) else
                           "object mask is not a regular file (a FIFO, device or dangling link): give the mask file")
    m = np.asarray(load_npy(path, "object mask") if ext == ".npy"
                   else read_image(path, cv2.IMREAD_UNCHANGED, what="object mask"))
    if m.ndim == 3 and m.shape[2] in (3, 4):
        raise CaptureError(path, f"object mask is a colour image (shape {m.shape}): it must hold one instance id per "
                                 "pixel (single channel, 0 = background, k = object k); save the ids, not a "
                                 "coloured visualisation")
    if m.ndim != 2:
        raise CaptureError(path, f"object mask must be (H, W) instance ids, got shape {m.shape}")
    if m.dtype == bool:
        m = m.astype(np.uint8)
    if m.dtype.kind not in "ui":
        raise CaptureError(path, f"object mask must hold integer instance ids, got {m.dtype}")
    if (m.shape[1], m.shape[0]) != tuple(size):
        raise CaptureError(path, f"object mask is {m.shape[1]}x{m.shape[0]} but the colour image is "
                                 f"{size[0]}x{size[1]}; make the mask over this capture's colour image")
    lo, hi = int(m.min()), int(m.max())
    if lo < 0 or hi > 65535:
        raise CaptureError(path, f"object mask ids must be 0..65535 (0 = background), got {lo}..{hi}")
    if hi == 0:
        raise CaptureError(path, "object mask is zero everywhere: no object in it (0 = background, k = object k)")
    return m.astype(np.int32)


def _given_masks(scene: Scene, mask, workspace_mask) -> Scene:
    """``scene`` with the object mask and the workspace mask given on the command line (each
    read against the scene's colour image size; a given one replaces the scene's own)."""
    from goalgrasp_data.scene.workspace import Workspace, read_mask

    size = (scene.camera.width, scene.camera.height)
    if mask is not None:
        m = read_instance_mask(mask, size)
        if scene.gt is not None:
            ids = {o.object_id for o in scene.gt.objects}
            extra = sorted(set(np.unique(m).tolist()) - {0} - ids)
            if extra:
                raise CaptureError(Path(mask), f"object mask holds id(s) {extra[:10]} that the capture's gt.json has "
                                               f"no object for (its ids: {sorted(ids)}); use those ids")
        scene = replace(scene, instance_mask=m)
    if workspace_mask is not None:
        wm = read_mask(workspace_mask, size)
        ws = scene.workspace
        ws = Workspace(mask=wm, origin=str(workspace_mask)) if ws is None else \
            replace(ws, mask=wm, origin=str(workspace_mask))
        scene = replace(scene, workspace=ws)
    return scene


__all__ = ["DEPTH_EXTS", "IMPORT_KINDS", "INTRINSICS_KEYS", "Intrinsics", "check_depth_units", "import_capture",
           "is_graspnet_example", "list_azure_kinect_frames", "read_azure_kinect", "read_depth_file", "read_generic",
           "read_graspnet_example", "read_graspnet_view", "read_instance_mask", "read_intrinsics",
           "read_intrinsics_file"]


# ----------------------------------------------------------------------------------------------
# generic colour + depth + intrinsics

#: depth files the generic importer reads
DEPTH_EXTS = (".png", ".npy", ".tif", ".tiff", ".exr")
#: a capture's median valid depth (metres) outside this range is taken for a depth in the wrong
#: unit (RGB-D cameras read from ~0.1 m, e.g. RealSense D405 at 7 cm, to ~10 m)
PLAUSIBLE_MEDIAN_DEPTH_M = (0.05, 15.0)


def read_depth_file(path: str | Path, depth_scale: float | None,
                    size: tuple[int, int]) -> tuple[np.ndarray, float, bool]:
    """Read a depth file of any ``DEPTH_EXTS`` kind as (H, W) float32 z-depth in metres (0 = no
    reading), registered to a colour image of ``size`` (width, height). Returns (depth, scale used,
    whether the file held float depth).

    ``depth_scale`` is the file's units per metre; None means 1000 (mm) for integer depth (uint16
    PNG, integer ``.npy``) and 1 (metres) for float depth (float ``.npy``, 32-bit ``.tiff``, ``.exr``).
    NaN and inf in float depth are no reading (0); a negative depth is an error.
    """
    import cv2

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in DEPTH_EXTS:
        raise CaptureError(path, f"depth file must be one of {', '.join(DEPTH_EXTS)}, got {ext or 'no extension'!r}")
    if not path.is_file():
        raise CaptureError(path, "depth file is missing")
    if ext == ".npy":
        raw = _load_npy(path)
    else:
        from goalgrasp_data.safe_read import read_image

        try:
            raw = read_image(path, cv2.IMREAD_UNCHANGED, what="depth image")
        except CaptureError as e:
            if ext == ".exr" and "size limit" not in e.problem:
                raise CaptureError(path, "cannot be read: the installed OpenCV reads no OpenEXR; save the depth as a "
                                         "float32 .npy (metres) or 32-bit .tiff instead") from None
            raise
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise CaptureError(path, f"depth must be single-channel (H, W), got shape {raw.shape}")
    if (raw.shape[1], raw.shape[0]) != tuple(size):
        raise CaptureError(path, f"depth is {raw.shape[1]}x{raw.shape[0]} but the colour image is "
                                 f"{size[0]}x{size[1]}: register depth to the colour camera first")
    if raw.dtype.kind in "ui" and raw.dtype.itemsize >= 2:
        scale = 1000.0 if depth_scale is None else float(depth_scale)
        if raw.dtype.kind == "i" and (raw < 0).any():
            raise CaptureError(path, f"depth holds negative values (min {int(raw.min())}): not a depth image")
        d = raw.astype(np.float64)
    elif raw.dtype.kind == "f":
        scale = 1.0 if depth_scale is None else float(depth_scale)
        d = np.where(np.isfinite(raw), raw, 0.0).astype(np.float64)
        if (d < 0).any():
            raise CaptureError(path, f"depth holds negative values (min {float(d.min()):g}): not a z-depth image")
    else:
        raise CaptureError(path, f"depth must be uint16 (or another integer of 16+ bits) or float, got {raw.dtype}; "
                                 "an 8-bit image is a visualisation, not depth")
    if not (math.isfinite(scale) and scale > 0):
        raise CaptureError(path, f"depth scale must be a positive number of units per metre, got {scale}")
    if not d.any():
        raise CaptureError(path, "depth is zero everywhere: no valid readings (check the sensor or the file)")
    return (d / scale).astype(np.float32), scale, raw.dtype.kind == "f"


def check_depth_units(path: str | Path, depth: np.ndarray, scale: float) -> None:
    """Refuse depth whose median valid reading (metres) lies outside ``PLAUSIBLE_MEDIAN_DEPTH_M``:
    it is in another unit than the scale says (``path`` named, with the scale that would fit)."""
    v = depth[depth > 0]
    med = float(np.median(v))
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    if lo <= med <= hi:
        return
    fit = scale * med            # units per metre that would put the median at 1 m
    guess = min((1.0, 1000.0, 10000.0, 100.0), key=lambda c: abs(math.log10(fit / c)))
    raise CaptureError(path, f"median depth {med:g} m with {scale:g} units per metre is not a tabletop "
                             f"distance ({lo}-{hi} m): the file is in another unit; pass --depth-scale {guess:g} "
                             "(1 = metres, 1000 = millimetres, 10000 = 0.1 mm)")


def _k_from(path: Path, m, what: str) -> np.ndarray:
    try:
        K = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(path, f"{what} must be numbers, got {m!r}") from None
    if K.shape == (9,):
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise CaptureError(path, f"{what} must be a 3x3 matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise CaptureError(path, f"{what} holds NaN or inf: {K.tolist()}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise CaptureError(path, f"{what} {K.tolist()} is not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                                 "(row-major; transpose it if it was written column-major)")
    return K


#: the keys an intrinsics JSON may hold (``read_intrinsics``); any other key is refused by name
INTRINSICS_KEYS = {
    "K": "3x3 row-major, pixels (our camera.json too)",
    "intrinsic_matrix": "Open3D: 9 numbers column-major (or 3x3 row-major)",
    "fx": "focal length x, pixels", "fy": "focal length y, pixels",
    "cx": "principal point x, pixels", "cy": "principal point y, pixels",
    "ppx": "RealSense's name for cx", "ppy": "RealSense's name for cy",
    "width": "image width, must match the colour image", "height": "image height, must match",
    "depth_scale": "depth file units per metre (1000 = mm, 10000 = 0.1 mm, 1 = metres)",
    "coeffs": "RealSense distortion coefficients: all zero only (undistorted images)",
    "model": "RealSense distortion model name (with coeffs all zero)",
    "D": "ROS CameraInfo distortion: all zero only", "distortion_model": "ROS CameraInfo (with D all zero)",
    "R": "ROS CameraInfo rectification rotation (stereo; not used)",
    "P": "ROS CameraInfo projection matrix (not used: K is)", "binning_x": "ROS CameraInfo: 0 or 1",
    "binning_y": "ROS CameraInfo: 0 or 1", "roi": "ROS CameraInfo: empty or the whole image",
    "header": "ROS CameraInfo message header (not used)",
    "schema_version": "our camera.json", "table_from_cam": "our camera.json: 4x4 camera -> table, or null",
    "base_from_cam": "our camera.json: 4x4 camera -> robot base", "device": "free text",
    **{k: "Open3D sensor metadata (not used)" for k in OPEN3D_METADATA_KEYS},
}
#: keys other tools use for the depth unit: refused (never ignored), because ignoring them reads
#: the depth in the wrong unit; the message says how to write it as ``depth_scale``
DEPTH_UNIT_SPELLINGS = ("depthScale", "depthscale", "DepthScale", "depth_factor", "factor_depth", "depthFactor",
                        "depth_unit", "depth_units", "depthUnit", "depth_scale_m", "depth_scale_mm", "depth_scaling",
                        "scale", "units", "unit", "png_depth_scale")
#: distortion keys of other tools: refused, with how to go on (this project does not undistort);
#: the accepted ones (``coeffs``, ``D``) only when all zero
DISTORTION_SPELLINGS = ("d", "dist", "distortion", "dist_coeffs", "distortion_coefficients", "distCoeffs",
                        "k1", "k2", "k3", "p1", "p2")
_UNDISTORT = ("this project does not undistort: undistort the colour and depth images first; if they are "
              "rectified already (ROS image_rect, RealSense aligned colour), give the rectified camera's matrix as K "
              "(ROS: the first three columns of P) and write the distortion as zeros")


@dataclass(frozen=True)
class Intrinsics:
    """What an intrinsics file says: ``K`` (3, 3) pixels; ``depth_scale`` (depth file units per
    metre) where the file gives one, else None; ``table_from_cam`` / ``base_from_cam`` (4, 4,
    metres, OpenCV camera frame) where the file (our ``camera.json``) gives them, else None."""

    K: np.ndarray
    depth_scale: float | None = None
    table_from_cam: np.ndarray | None = None
    base_from_cam: np.ndarray | None = None


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _depth_scale_value(path: Path, key: str, v) -> float:
    if not _number(v) or not math.isfinite(v) or v <= 0:
        raise CaptureError(path, f"{key} must be a positive number of depth units per metre (1000 = mm, "
                                 f"10000 = 0.1 mm), got {v!r}")
    if v < 1:
        fix = f"pass --depth-scale {1 / v:g}" if key.startswith("--") else f"write \"{key}\": {1 / v:g}"
        raise CaptureError(path, f"{key} is {v!r}, less than one unit per metre: that is metres per unit (as "
                                 f"RealSense's get_depth_scale() gives it); here it is units per metre: {fix}")
    return float(v)


def _refuse_unknown_keys(path: Path, d: dict, keys=None) -> None:
    """Refuse every key of ``d`` outside ``keys`` (default ``INTRINSICS_KEYS``), naming it, its
    value and the accepted keys; a depth-unit or distortion key also gets its fix."""
    keys = INTRINSICS_KEYS if keys is None else keys
    accepted = ", ".join(keys)
    for key, v in d.items():
        if key in DEPTH_UNIT_SPELLINGS or (key not in keys and any(w in key.lower() for w in ("scale", "factor", "unit"))):
            hint = ""
            if _number(v) and math.isfinite(v) and v > 0:
                hint = (f" (if {v:g} is units per metre: \"depth_scale\": {v:g}; if it is metres per unit: "
                        f"\"depth_scale\": {1 / v:g})")
            raise CaptureError(path, f"key {key!r} (value {v!r}) is not read: the depth unit is read only from "
                                     f"depth_scale, in depth units per metre (1000 = mm, 10000 = 0.1 mm); rename "
                                     f"it{hint}, or give --depth-scale. Accepted keys: {accepted}")
        if key in DISTORTION_SPELLINGS:
            raise CaptureError(path, f"key {key!r} (value {v!r}) is not read: {_UNDISTORT}, and remove the key. "
                                     f"Accepted keys: {accepted}")
        if key not in keys:
            raise CaptureError(path, f"unknown key {key!r} (value {v!r}); an intrinsics JSON holds only: "
                                     f"{accepted}; remove the key, or rename it to the accepted one it means")


def _read_k_text(path: Path) -> list[float]:
    """The nine numbers of a 3x3 matrix written as text (three rows, whitespace or commas between
    numbers: arc-robot-vision's ``*-intrinsics.txt``, ``np.savetxt``), row-major."""
    from goalgrasp_data.safe_read import read_file_bytes

    if not path.is_file():
        raise CaptureError(path, "intrinsics file is missing")
    try:
        text = read_file_bytes(path, 64 << 10, "intrinsics file").decode("utf-8")
    except UnicodeDecodeError as e:
        raise CaptureError(path, f"not UTF-8 text (byte {e.start}); a .txt intrinsics file holds 9 numbers") from None
    tokens = text.replace(",", " ").split()
    vals = []
    for t in tokens:
        try:
            vals.append(float(t))
        except ValueError:
            raise CaptureError(path, f"{t[:40]!r} is not a number; a .txt intrinsics file holds the 3x3 matrix "
                                     "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] as 9 numbers, row by row") from None
    if len(vals) != 9:
        raise CaptureError(path, f"holds {len(vals)} numbers; a .txt intrinsics file holds the 3x3 matrix as 9 "
                                 "numbers, row by row")
    return vals


def read_intrinsics(path: str | Path, width: int, height: int) -> Intrinsics:
    """What an intrinsics file says about a ``width`` x ``height`` colour image (``Intrinsics``).

    ``.npy``: a 3x3 array (GraspNet's ``camK.npy``). ``.txt``: the 3x3 matrix as 9 numbers, row
    by row (arc-robot-vision's ``camera-intrinsics.txt``, ``np.savetxt``). ``.json``: an object
    with ``K`` (3x3, or 9 numbers row-major; our ``camera.json`` too, whose ``table_from_cam`` and ``base_from_cam``
    are kept), or Open3D's ``intrinsic_matrix`` (9 numbers column-major,
    ``o3d.io.write_pinhole_camera_intrinsic``), or ``fx``, ``fy``, ``cx`` (``ppx``), ``cy``
    (``ppy``); optional ``width`` / ``height`` must match the image; optional ``depth_scale``
    (depth units per metre). Every key outside ``INTRINSICS_KEYS`` is refused by name: an
    ignored key could change what the numbers mean (a depth unit, a distortion).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".npy":
        if not path.is_file():
            raise CaptureError(path, "intrinsics file is missing")
        return Intrinsics(_k_from(path, _load_npy(path), "the intrinsics array"))
    if ext == ".txt":
        return Intrinsics(_k_from(path, _read_k_text(path), "the 3x3 matrix"))
    if ext != ".json":
        raise CaptureError(path, f"intrinsics must be a .json file, a 3x3 .npy (camK) or a 3x3 .txt, got "
                                 f"{ext or 'no extension'!r}")
    d = _read_json_object(path)
    _refuse_unknown_keys(path, d)
    for a, b in (("cx", "ppx"), ("cy", "ppy")):
        if a in d and b in d:
            raise CaptureError(path, f"gives both {a} and {b} (RealSense's name for {a}); keep one")
        if b in d:
            d = {**d, a: d[b]}
    forms = [k for k in ("K", "intrinsic_matrix") if k in d] + (["fx"] if "fx" in d else [])
    if len(forms) > 1:
        raise CaptureError(path, f"gives the intrinsics twice ({', '.join(forms)}); keep one form")
    if "K" in d:
        K = _k_from(path, d["K"], "K")
    elif "intrinsic_matrix" in d:
        m = d["intrinsic_matrix"]
        if isinstance(m, list) and len(m) == 9 and not any(isinstance(v, list) for v in m):
            # Open3D writes Eigen's storage order: nine numbers, column-major
            K = _k_from(path, np.asarray(m, dtype=object).reshape(3, 3, order="F").tolist(),
                        "intrinsic_matrix (Open3D: 9 numbers, column-major)")
        else:
            K = _k_from(path, m, "intrinsic_matrix")
    elif all(k in d for k in ("fx", "fy", "cx", "cy")):
        vals = [d[k] for k in ("fx", "fy", "cx", "cy")]
        if not all(_number(v) for v in vals):
            raise CaptureError(path, f"fx, fy, cx, cy must be numbers, got {vals}")
        fx, fy, cx, cy = vals
        K = _k_from(path, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "fx, fy, cx, cy")
    else:
        raise CaptureError(path, "no intrinsics: expected K (3x3), Open3D's intrinsic_matrix, or fx, fy, cx, cy "
                                 f"(has: {', '.join(sorted(d)) or 'nothing'})")
    for key in ("fx", "fy", "cx", "cy"):
        if key in d and "fx" not in forms:
            raise CaptureError(path, f"gives {key} beside {forms[0]}; keep one form of the intrinsics")
    for key, n in (("width", width), ("height", height)):
        if key in d and d[key] != n:
            raise CaptureError(path, f"{key} is {d[key]!r} but the colour image's is {n}: intrinsics for another "
                                     "resolution (scale fx, fy, cx, cy, or use the matching image)")
    for key in ("coeffs", "D"):
        c = d.get(key)
        if c is None:
            continue
        if not (isinstance(c, list) and all(_number(v) for v in c)):
            raise CaptureError(path, f"{key} must be a list of numbers (distortion coefficients), got {c!r}")
        if any(v != 0 for v in c):
            raise CaptureError(path, f"{key} {c} is not all zero: {_UNDISTORT}")
    for key in ("binning_x", "binning_y"):
        if key in d and d[key] not in (0, 1):
            raise CaptureError(path, f"{key} is {d[key]!r}: K and width/height describe the unbinned image; give "
                                     "the binned image's intrinsics (divide fx, fy, cx, cy by the binning) as K")
    roi = d.get("roi")
    if roi is not None:
        full = isinstance(roi, dict) and (roi.get("width", 0), roi.get("height", 0)) in ((0, 0), (width, height)) \
            and not roi.get("x_offset") and not roi.get("y_offset")
        if not full:
            raise CaptureError(path, f"roi {roi!r} is a crop of the image: K is the full image's; give the crop's "
                                     "intrinsics (cx, cy minus the offsets) as K and drop roi")
    scale = _depth_scale_value(path, "depth_scale", d["depth_scale"]) if "depth_scale" in d else None
    mats = {}
    for key in ("table_from_cam", "base_from_cam"):
        v = d.get(key)
        if v is None:
            continue
        try:
            T = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise CaptureError(path, f"{key} must be a 4x4 matrix of numbers, got {v!r}") from None
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise CaptureError(path, f"{key} must be a finite 4x4 matrix (metres), got shape {T.shape}")
        mats[key] = T
    return Intrinsics(K, scale, mats.get("table_from_cam"), mats.get("base_from_cam"))


def read_intrinsics_file(path: str | Path, width: int, height: int) -> np.ndarray:
    """K (3, 3, pixels) of ``read_intrinsics``: the same checks (unknown keys refused)."""
    return read_intrinsics(path, width, height).K


def read_generic(rgb_path: str | Path, depth_path: str | Path, intrinsics_path: str | Path,
                 depth_scale: float | None = None) -> Scene:
    """A Scene from one colour image, one depth file registered to it (``read_depth_file``) and an
    intrinsics file (``read_intrinsics``). Depth: (H, W) float32 z-depth in metres in the
    OpenCV camera frame of the colour camera. The depth unit is ``depth_scale`` (the
    ``--depth-scale``), else the intrinsics file's ``depth_scale``, else the file kind's default;
    both given and different is refused. ``camera.depth_scale`` is an integer file's own scale
    (its values, up to 65535, are stored unchanged), or 1000 (mm, the precision our uint16
    ``depth.png`` keeps) for float depth and wider integers; ``table_from_cam`` the intrinsics
    file's (our ``camera.json``) or None (estimated later); no instance mask."""
    rgb_path, depth_path, intrinsics_path = Path(rgb_path), Path(depth_path), Path(intrinsics_path)
    rgb = read_rgb(rgb_path)
    H, W = rgb.shape[:2]
    intr = read_intrinsics(intrinsics_path, W, H)
    if depth_scale is not None:
        depth_scale = _depth_scale_value(depth_path, "--depth-scale", depth_scale)
        if intr.depth_scale is not None and intr.depth_scale != depth_scale:
            raise CaptureError(intrinsics_path, f"depth_scale is {intr.depth_scale:g} but --depth-scale is "
                                                f"{depth_scale:g}; give one (or the same in both)")
    elif intr.depth_scale is not None:
        depth_scale = intr.depth_scale
    depth, scale, is_float = read_depth_file(depth_path, depth_scale, (W, H))
    # stored as uint16 depth.png: an integer file's own values where they fit (bit for bit), else mm
    fits = not is_float and float(np.rint(float(depth.max()) * scale)) <= 65535
    cam = _make_camera(intrinsics_path, K=intr.K, width=W, height=H, depth_scale=scale if fits else 1000.0,
                       table_from_cam=intr.table_from_cam, base_from_cam=intr.base_from_cam)
    check_depth_units(depth_path, depth, scale)
    return Scene(rgb=rgb, depth=depth, camera=cam, name=rgb_path.stem)


# ----------------------------------------------------------------------------------------------
# gg-data import

def _capture_tree(src: Path) -> tuple[list[tuple[Path, str]], list[Path]]:
    """What importing the capture folder ``src`` copies: ([(relative path, file to read)],
    [relative folders]), walked without following links. A link is followed only to a regular
    file inside ``src`` (copied as that file); a link that leaves ``src``, a link to a folder
    (``self -> .`` would copy the capture into itself), a FIFO, socket or device is refused,
    named, before anything is read or written."""
    import stat

    root = Path(os.path.realpath(src))
    if not root.is_dir():
        raise CaptureError(src, "capture folder does not exist")
    files, dirs, todo = [], [], [Path()]
    while todo:
        rel = todo.pop()
        with os.scandir(src / rel) as it:
            entries = sorted(it, key=lambda e: e.name)
        for e in entries:
            r, p = rel / e.name, src / rel / e.name
            if e.is_symlink():
                real = os.path.realpath(p)
                if not Path(real).is_relative_to(root):
                    raise CaptureError(p, f"is a symbolic link to {real}, outside the capture {src}; a link out of "
                                          "the capture is never followed: copy the file into the capture (or "
                                          "remove the link) and import again")
                if not os.path.isfile(real):
                    raise CaptureError(p, f"is a symbolic link to {'a folder' if os.path.isdir(real) else 'no regular file'} "
                                          f"({real}); only links to files inside the capture are copied: remove it")
                files.append((r, real))
            elif e.is_dir(follow_symlinks=False):
                dirs.append(r)
                todo.append(r)
            elif e.is_file(follow_symlinks=False):
                files.append((r, str(p)))
            else:
                mode = e.stat(follow_symlinks=False).st_mode
                kind = "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device"
                raise CaptureError(p, f"is {kind}, not a regular file; a capture holds files and folders only: "
                                      "remove it")
    return files, sorted(dirs)


#: the layouts ``import_capture`` reads
IMPORT_KINDS = ("ours", "graspnet", "azure-kinect", "generic")


def import_capture(kind: str, src: str | Path, out: str | Path, overwrite: bool = False, **opts) -> Scene:
    """Bring one capture in as a capture folder of ours (``schemas/capture/README.md``) at ``out``,
    atomically (a hidden temporary sibling renamed into place). Returns the Scene written.

    ``kind``: ``ours`` (``src`` a capture folder: read and checked, then copied file for file,
    meshes and labels included), ``graspnet`` (``src`` a GraspNet-1Billion scene folder, opts
    ``camera``, ``ann_id``; or graspnet-baseline's example folder, ``read_graspnet_example``,
    which takes neither), ``azure-kinect`` (``src`` the recorder folder; opt ``frame``),
    ``generic`` (``src`` the colour image; opts ``depth``, ``intrinsics``, ``depth_scale``).
    Every kind takes opts ``mask`` (an object mask file, ``read_instance_mask``: becomes
    ``mask.png``) and ``workspace_mask`` (a workspace mask image: becomes ``workspace_mask.png``);
    each replaces the source's own and must be of the colour image's size. Depth in every kind
    must be plausible in metres (``check_depth_units``). Every bad input is a ``CaptureError``
    naming the file; a write that fails (full disk, read-only folder) an ``OutputError`` naming
    ``out``.
    """
    import shutil
    import uuid

    from goalgrasp_data.outputs import check_out, writing
    from goalgrasp_data.scene.capture_io import read_capture, replace_folder, write_capture

    if kind not in IMPORT_KINDS:
        raise ValueError(f"unknown capture layout {kind!r}; use one of {', '.join(IMPORT_KINDS)}")
    src, out = Path(src), Path(out)
    mask, workspace_mask = opts.get("mask"), opts.get("workspace_mask")

    # an existing out is replaced only when it is an unchanged import or with --overwrite, never
    # one that is, holds or lies in an input (README "Conventions", goalgrasp_data/outputs.py)
    check_out(out, command="import", inputs=[src, opts.get("depth"), opts.get("intrinsics"), mask, workspace_mask],
              walks=[src] if kind == "ours" else [], overwrite=overwrite)
    if kind == "ours":
        files, dirs = _capture_tree(src)              # refuses links out of the capture first
        scene = _given_masks(read_capture(src), mask, workspace_mask)
        check_depth_units(src / "depth.png", scene.depth, scene.camera.depth_scale)
        if out.resolve() == src.resolve() or src.resolve() in out.resolve().parents:
            raise CaptureError(out, f"is inside the capture {src} being imported; choose another --out")
        with writing(out):
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
            try:
                tmp.mkdir()
                for rel in dirs:
                    (tmp / rel).mkdir()
                for rel, real in files:
                    shutil.copyfile(real, tmp / rel)
                _write_given_masks(tmp, scene, mask, workspace_mask)
                copied = read_capture(tmp)                 # the copy reads back as the original did
                same = np.array_equal(copied.depth, scene.depth) and np.array_equal(copied.rgb, scene.rgb)
                if mask is not None:
                    same &= np.array_equal(copied.instance_mask, scene.instance_mask)
                if workspace_mask is not None:
                    same &= copied.workspace is not None and np.array_equal(copied.workspace.mask, scene.workspace.mask)
                if not same:
                    raise CaptureError(tmp, "the copy does not read back as the original; disk problem?")
                replace_folder(tmp, out, "import")
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        return scene
    if kind == "graspnet" and is_graspnet_example(src):
        given = [f"--{n}" for n, k in (("camera", "camera"), ("view", "ann_id")) if opts.get(k) is not None]
        if given:
            raise CaptureError(src, f"is graspnet-baseline's example layout (color.png, depth.png, meta.mat: one "
                                    f"view of one camera); {' and '.join(given)} select a view of a GraspNet-1Billion "
                                    "scene folder: drop them")
        scene = read_graspnet_example(src)
        check_depth_units(src / "depth.png", scene.depth, scene.camera.depth_scale)
    elif kind == "graspnet":
        scene = read_graspnet_view(src, opts.get("camera") or "kinect", opts.get("ann_id") or 0)
        stem = f"{int(opts.get('ann_id') or 0):04d}"
        check_depth_units(src / (opts.get("camera") or "kinect") / "depth" / f"{stem}.png", scene.depth,
                          scene.camera.depth_scale)
    elif kind == "azure-kinect":
        frame = opts.get("frame")
        if frame is None:
            frame = 0
        elif isinstance(frame, str) and frame.isdigit() and frame not in list_azure_kinect_frames(src):
            frame = int(frame)                         # an index; a frame name (file stem) wins
        scene = read_azure_kinect(src, frame)
        check_depth_units(src / "depth" / f"{scene.name.rsplit('/', 1)[-1]}.png", scene.depth,
                          scene.camera.depth_scale)
    else:
        if opts.get("depth") is None or opts.get("intrinsics") is None:
            raise CaptureError(src, "a generic import needs the depth file and the intrinsics file "
                                    "(--depth, --intrinsics)")
        scene = read_generic(src, opts["depth"], opts["intrinsics"], opts.get("depth_scale"))
    scene = _given_masks(scene, mask, workspace_mask)
    with writing(out):
        if out.exists() and not out.is_symlink() and not any(out.iterdir()):
            out.rmdir()
        write_capture(scene, out, overwrite=True, command="import")      # out passed check_out above
    return scene


def _write_given_masks(folder: Path, scene: Scene, mask, workspace_mask) -> None:
    """Write the masks given to an import of our own layout into its copy ``folder``: ``mask.png``
    (uint16 ids) and ``workspace_mask.png`` (0/255); a copied ``workspace.json`` that names
    another mask file is pointed at ``workspace_mask.png`` (its box kept)."""
    import json

    import cv2

    from goalgrasp_data.safe_read import write_image
    from goalgrasp_data.scene.workspace import WORKSPACE_JSON, WORKSPACE_MASK

    png = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    if mask is not None:
        write_image(folder / "mask.png", scene.instance_mask.astype(np.uint16), png)
    if workspace_mask is not None:
        write_image(folder / WORKSPACE_MASK, scene.workspace.mask.astype(np.uint8) * 255, png)
        js = folder / WORKSPACE_JSON
        if js.is_file():
            d = json.loads(js.read_text())        # read_capture(src) validated it
            if d.get("mask") not in (None, WORKSPACE_MASK):
                d["mask"] = WORKSPACE_MASK
                js.write_text(json.dumps(d, indent=1))
