"""Read and write capture folders (layout: ``schemas/capture/README.md``).

The I/O edge of the scene stage: every file problem becomes a ``CaptureError`` naming the file
and the fix. Depth is converted once, here, from the file's integer units to float32 metres.
"""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import CaptureError, ConfigError
from goalgrasp_data.geometry.box3d import Box3D
from goalgrasp_data.scene.model import Camera, ObjectGT, Scene, SceneGT, ShapeClass
from goalgrasp_data.schemas import validate_json

CAPTURE_SCHEMA_VERSION = "1.0.0"
RGB_NAMES = ("rgb.png", "rgb.jpg", "rgb.jpeg")


def _imread(path: Path, flags: int) -> np.ndarray:
    """``safe_read.read_image``: OpenCV decodes the file's bytes and never sees the path (any
    bytes in a folder name are fine); the size is checked from the header first."""
    from goalgrasp_data.safe_read import read_image

    return read_image(path, flags)


def read_rgb(path: str | Path) -> np.ndarray:
    """Read a colour image as (H, W, 3) uint8 RGB. 8-bit grey or RGBA files are converted."""
    import cv2

    path = Path(path)
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint8:
        raise CaptureError(path, f"colour image must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1])


def read_depth(path: str | Path, depth_scale: float, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a uint16 depth PNG (``depth_scale`` units per metre) as (H, W) float32 metres.

    ``size`` (width, height), if given, must match. All-zero depth is an error.
    """
    import cv2

    path = Path(path)
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise CaptureError(path, f"depth must be a single-channel uint16 PNG (units of 1/{depth_scale:g} m), "
                                 f"got {raw.dtype} with shape {raw.shape}")
    if size is not None and (raw.shape[1], raw.shape[0]) != tuple(size):
        raise CaptureError(path, f"depth is {raw.shape[1]}x{raw.shape[0]} but the camera says "
                                 f"{size[0]}x{size[1]}; register depth to the colour image first")
    if not raw.any():
        raise CaptureError(path, "depth is zero everywhere: no valid readings (check the sensor or the file)")
    return (raw.astype(np.float32) / np.float32(depth_scale)).astype(np.float32)


def _read_json(path: Path, schema: str | None) -> dict:
    if not path.is_file():
        raise CaptureError(path, "file is missing")
    from goalgrasp_data.config_io import load_json_file

    try:
        data = load_json_file(path)
    except ConfigError as e:
        raise CaptureError(path, str(e).removeprefix(f"{path}: ")) from None
    if schema is not None:
        problems = validate_json(data, schema)
        if problems:
            raise CaptureError(path, "does not match schema " + schema + ": " + "; ".join(problems))
    return data


def camera_to_json(cam: Camera) -> dict:
    d = {"schema_version": CAPTURE_SCHEMA_VERSION, "width": cam.width, "height": cam.height,
         "K": cam.K.tolist(), "depth_scale": cam.depth_scale,
         "table_from_cam": None if cam.table_from_cam is None else cam.table_from_cam.tolist()}
    if cam.base_from_cam is not None:
        d["base_from_cam"] = cam.base_from_cam.tolist()
    return d


def read_camera(path: str | Path) -> Camera:
    """Read ``camera.json`` (schema ``camera.v1``) into a Camera."""
    path = Path(path)
    d = _read_json(path, "capture/camera.v1")
    _check_major(path, d["schema_version"])
    try:
        return Camera(K=d["K"], width=d["width"], height=d["height"], depth_scale=d.get("depth_scale", 1000.0),
                      table_from_cam=d.get("table_from_cam"), base_from_cam=d.get("base_from_cam"))
    except ValueError as e:
        raise CaptureError(path, str(e)) from None


def _check_major(path: Path, version: str):
    major = int(str(version).split(".")[0])
    ours = int(CAPTURE_SCHEMA_VERSION.split(".")[0])
    if major < ours:
        raise CaptureError(path, f"schema_version {version} is older than {CAPTURE_SCHEMA_VERSION}; "
                                 "re-export the capture with this version of gg-data")
    if major > ours:
        raise CaptureError(path, f"schema_version {version} is newer than this gg-data reads "
                                 f"({CAPTURE_SCHEMA_VERSION}); upgrade goalgrasp-data")


def gt_to_json(gt: SceneGT) -> dict:
    return {
        "schema_version": CAPTURE_SCHEMA_VERSION, "mix": gt.mix, "seed": gt.seed, "index": gt.index,
        "target_id": gt.target_id, "extra": gt.extra,
        "objects": [{"id": o.object_id, "category": o.category, "shape_class": str(o.shape_class),
                     "box_table": o.box_table.to_dict(), "table_from_obj": np.asarray(o.table_from_obj).tolist(),
                     "mesh": o.mesh, "visible_fraction": o.visible_fraction, "visible_px": o.visible_px,
                     "amodal_px": o.amodal_px} for o in gt.objects],
    }


def read_gt(path: str | Path) -> SceneGT:
    """Read ``gt.json`` (schema ``gt.v1``): boxes in the table frame, metres."""
    path = Path(path)
    d = _read_json(path, "capture/gt.v1")
    _check_major(path, d["schema_version"])
    objs = []
    for i, o in enumerate(d["objects"]):
        try:
            objs.append(ObjectGT(object_id=o["id"], category=o["category"], shape_class=ShapeClass(o["shape_class"]),
                                 box_table=Box3D.from_dict(o["box_table"]), table_from_obj=np.asarray(o["table_from_obj"], float),
                                 mesh=o.get("mesh"), visible_fraction=o.get("visible_fraction", 1.0),
                                 visible_px=o.get("visible_px", 0), amodal_px=o.get("amodal_px", 0)))
        except ValueError as e:
            raise CaptureError(path, f"objects[{i}]: {e}") from None
    return SceneGT(tuple(objs), d.get("mix"), d.get("seed"), d.get("index"), d.get("target_id"), d.get("extra") or {})


def find_rgb(folder: Path) -> Path:
    for n in RGB_NAMES:
        if (folder / n).is_file():
            return folder / n
    raise CaptureError(folder, f"no colour image: expected one of {', '.join(RGB_NAMES)}")


def read_capture(folder: str | Path) -> Scene:
    """Read a capture folder in our layout (``schemas/capture/README.md``) into a Scene."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CaptureError(folder, "capture folder does not exist")
    cam = read_camera(folder / "camera.json")
    rgb_path = find_rgb(folder)
    rgb = read_rgb(rgb_path)
    if rgb.shape[:2] != (cam.height, cam.width):
        raise CaptureError(rgb_path, f"image is {rgb.shape[1]}x{rgb.shape[0]} but camera.json says "
                                     f"{cam.width}x{cam.height}: intrinsics do not fit the image")
    depth = read_depth(folder / "depth.png", cam.depth_scale, (cam.width, cam.height))
    mask = None
    if (folder / "mask.png").exists():
        import cv2
        m = _imread(folder / "mask.png", cv2.IMREAD_UNCHANGED)
        if m.shape != (cam.height, cam.width) or m.dtype not in (np.uint8, np.uint16):
            raise CaptureError(folder / "mask.png", f"instance mask must be ({cam.height}, {cam.width}) "
                                                    f"uint8/uint16, got {m.shape} {m.dtype}")
        mask = m.astype(np.int32)
    gt = read_gt(folder / "gt.json") if (folder / "gt.json").exists() else None
    from goalgrasp_data.scene.workspace import capture_workspace

    ws = capture_workspace(folder, (cam.width, cam.height))
    return Scene(rgb=rgb, depth=depth, camera=cam, instance_mask=mask, gt=gt, name=folder.name, workspace=ws)


def _write_png(path: Path, img: np.ndarray):
    import cv2

    from goalgrasp_data.safe_read import write_image

    write_image(path, img, [cv2.IMWRITE_PNG_COMPRESSION, 1])


def write_capture(scene: Scene, folder: str | Path, meshes: dict[str, object] | None = None,
                  jpeg_quality: int | None = None, overwrite: bool = False, command: str | None = None) -> Path:
    """Write a Scene as a capture folder, atomically: all files or none.

    Files go to a hidden temporary sibling folder that is renamed into place (``os.replace``).
    ``meshes`` maps relative paths (``meshes/1.ply``) to trimesh meshes to store beside.
    Depth is stored as uint16 in ``camera.depth_scale`` units per metre (rounded; values beyond
    the uint16 range become 0 = no reading).
    """
    import cv2

    folder = Path(folder)
    if folder.exists() and not overwrite:
        raise CaptureError(folder, "already exists; pass overwrite=True to replace it")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.parent / f".{folder.name}.partial-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        cam = scene.camera
        if jpeg_quality is None:
            _write_png(tmp / "rgb.png", scene.rgb[..., ::-1])
        else:
            from goalgrasp_data.safe_read import write_image

            write_image(tmp / "rgb.jpg", scene.rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        d = np.rint(np.nan_to_num(scene.depth, nan=0.0) * cam.depth_scale)
        d = np.where((d > 0) & (d <= 65535), d, 0).astype(np.uint16)
        _write_png(tmp / "depth.png", d)
        if scene.instance_mask is not None:
            _write_png(tmp / "mask.png", scene.instance_mask.astype(np.uint16))
        (tmp / "camera.json").write_text(json.dumps(camera_to_json(cam), indent=1))
        if scene.gt is not None:
            (tmp / "gt.json").write_text(json.dumps(gt_to_json(scene.gt), indent=1))
        if scene.workspace is not None:
            from goalgrasp_data.scene.workspace import WORKSPACE_JSON, WORKSPACE_MASK, workspace_to_json

            (tmp / WORKSPACE_JSON).write_text(json.dumps(workspace_to_json(scene.workspace), indent=1))
            if scene.workspace.mask is not None:
                _write_png(tmp / WORKSPACE_MASK, scene.workspace.mask.astype(np.uint8) * 255)
        for rel, mesh in (meshes or {}).items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            mesh.export(tmp / rel)
        replace_folder(tmp, folder, command)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def replace_folder(tmp: Path, folder: Path, command: str | None = None) -> None:
    """Put the finished folder ``tmp`` in the place of ``folder`` (``outputs.swap_in``: an atomic
    exchange, so a crash leaves either the old or the new folder under its name, never a
    half-written one); with ``command`` the folder carries that command's output marker."""
    from goalgrasp_data.outputs import swap_in

    swap_in(tmp, folder, command)
