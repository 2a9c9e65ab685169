"""Read RGB-D captures in other tools' folder layouts, as they come, into a ``Scene``.

Two layouts (``schemas/capture/README.md``, "Foreign layouts"):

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
      scene_XXXX/<camera>/label/NNNN.png    instance mask: object id + 1, 0 background
      scene_XXXX/<camera>/meta/NNNN.mat     intrinsic_matrix (3x3), factor_depth, cls_indexes, poses
      scene_XXXX/<camera>/camera_poses.npy  (256, 4, 4): cam0_from_cam of each view
      scene_XXXX/<camera>/cam0_wrt_table.npy (4, 4): table_from_cam0

Frames and units, as everywhere in goalgrasp_data: the camera frame is OpenCV's (x right, y down,
z forward); lengths in metres; transforms ``a_from_b`` with ``p_a = a_from_b @ p_b``. Depth is
converted once, here, from the file's integer units to (H, W) float32 z-depth in metres (0 = no
reading). Every bad input raises ``CaptureError`` naming the file and the problem.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import CaptureError
from goalgrasp_data.scene.capture_io import _imread, _read_json, read_depth, read_rgb
from goalgrasp_data.scene.model import Camera, Scene

AZURE_COLOR_EXTS = (".jpg", ".jpeg", ".png")
GRASPNET_CAMERAS = ("kinect", "realsense")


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


def _read_azure_intrinsic(path: Path) -> tuple[np.ndarray, int, int]:
    """(K, width, height) from Open3D's PinholeCameraIntrinsic JSON (``intrinsic_matrix`` column-major)."""
    d = _read_json_object(path)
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
    return K, w, h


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

    K, w, h = _read_azure_intrinsic(folder / "intrinsic.json")
    depth_scale = 1000.0
    cfg_path = folder / "config.json"
    if cfg_path.exists():
        cfg = _read_json_object(cfg_path)
        if "depth_scale" in cfg:
            ds = cfg["depth_scale"]
            if isinstance(ds, bool) or not isinstance(ds, (int, float)) or not (math.isfinite(ds) and ds > 0):
                raise CaptureError(cfg_path, f"depth_scale must be a positive number (units per metre), got {ds!r}")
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
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise CaptureError(path, f"cannot be read as a .npy array: {e}") from None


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


def _read_graspnet_meta(path: Path) -> tuple[np.ndarray, float]:
    if not path.is_file():
        raise CaptureError(path, "file is missing")
    import scipy.io

    try:
        meta = scipy.io.loadmat(str(path))
    except NotImplementedError as e:   # MATLAB v7.3 (HDF5) files
        raise CaptureError(path, f"cannot be read by scipy.io.loadmat ({e}); save it as a v5/v7 .mat") from None
    except Exception as e:  # noqa: BLE001 - scipy raises ValueError, TypeError, OSError, ... on bad files
        raise CaptureError(path, f"cannot be read as a MATLAB .mat file: {type(e).__name__}: {e}") from None
    missing = [k for k in ("intrinsic_matrix", "factor_depth") if k not in meta]
    if missing:
        have = sorted(k for k in meta if not k.startswith("__"))
        raise CaptureError(path, f"missing key(s) {', '.join(missing)} (has: {', '.join(have) or 'none'}); "
                                 "a GraspNet meta file needs intrinsic_matrix (3x3) and factor_depth")
    try:
        K = np.asarray(meta["intrinsic_matrix"], dtype=np.float64)
        factor = np.asarray(meta["factor_depth"], dtype=np.float64).ravel()
    except (TypeError, ValueError) as e:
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
    (instance mask), ``meta/NNNN.mat`` (``intrinsic_matrix`` 3x3 and ``factor_depth``, read with
    scipy.io.loadmat) and, when both are present, ``camera_poses.npy`` and ``cam0_wrt_table.npy``.
    ``camK.npy`` is not read: the per-view ``meta`` intrinsics are used (as graspnet-baseline does).

    Returns a Scene in the OpenCV camera frame (x right, y down, z forward) of that camera:
    rgb (H, W, 3) uint8 RGB; depth (H, W) float32 z-depth in metres (file / factor_depth, 0 = no
    reading); camera.K in pixels with ``depth_scale = factor_depth``; instance_mask (H, W) int32
    with GraspNet's values kept (0 background, k = GraspNet object id k - 1, i.e. the label PNG's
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
        raise CaptureError(scene_dir, "GraspNet scene folder does not exist")
    cam_dir = scene_dir / camera
    if not cam_dir.is_dir():
        have = sorted(p.name for p in scene_dir.iterdir() if p.is_dir())
        raise CaptureError(cam_dir, f"camera folder is missing (the scene has: {', '.join(have) or 'nothing'})")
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
    m = _imread(label_path, cv2.IMREAD_UNCHANGED)
    if m.ndim != 2 or m.dtype not in (np.uint8, np.uint16):
        raise CaptureError(label_path, f"instance label must be a single-channel uint8/uint16 PNG, "
                                       f"got {m.dtype} with shape {m.shape}")
    if m.shape != (H, W):
        raise CaptureError(label_path, f"label is {m.shape[1]}x{m.shape[0]} but the colour image is {W}x{H}")
    return Scene(rgb=rgb, depth=depth, camera=cam, instance_mask=m.astype(np.int32),
                 name=f"{scene_dir.name}/{camera}/{stem}")


__all__ = ["list_azure_kinect_frames", "read_azure_kinect", "read_graspnet_view"]
