"""The table plane of a capture, where the stages need it given or estimated, and its picture.

``table_from_cam`` (4, 4) maps the OpenCV camera frame to the gravity-aligned table frame (z up,
origin on the table plane), metres. A plane given (the capture's ``camera.json`` or a file named
on the command line) always wins over an estimate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from goalgrasp_data.errors import CaptureError, ConfigError, GeometryError
from goalgrasp_data.geometry.transforms import check_rigid


def camera_height(table_from_cam: np.ndarray) -> float:
    """Height (metres) of the camera centre above the table plane: z of the camera's origin in
    the table frame (``table_from_cam[2, 3]``); > 0 for a camera above its table."""
    return float(np.asarray(table_from_cam, dtype=np.float64)[2, 3])


def check_camera_above(table_from_cam: np.ndarray, where: str) -> np.ndarray:
    """``table_from_cam`` if the camera is above its table, else ``GeometryError`` naming ``where``
    (the table is upside down or the camera is under it)."""
    h = camera_height(table_from_cam)
    if not h > 0:
        raise GeometryError(f"{where}: the camera centre is {abs(h):.3f} m {'below' if h < 0 else 'on'} its table "
                            f"(height {h:.3f} m in the table frame; the table's z must point towards the camera); "
                            "fix table_from_cam (gg-data plane CAPTURE shows the fit)")
    return table_from_cam


def read_table_from_cam(path: str | Path) -> np.ndarray:
    """``table_from_cam`` (4, 4) from a JSON file: a 4x4 list, or an object with a
    ``table_from_cam`` key (a ``camera.json``). Errors name the file and what is wrong."""
    from goalgrasp_data.config_io import load_json_file

    path = Path(path)
    try:
        d = load_json_file(path)
    except ConfigError as e:
        raise CaptureError(path, str(e).removeprefix(f"{path}: ")) from None
    T = d.get("table_from_cam") if isinstance(d, dict) else d
    if T is None:
        raise CaptureError(path, "no table_from_cam: give a 4x4 list, or an object with a 4x4 'table_from_cam'")
    try:
        T = check_rigid(np.asarray(T, dtype=np.float64), "table_from_cam")
    except (GeometryError, ValueError, TypeError) as e:
        raise CaptureError(path, str(e)) from None
    try:
        return check_camera_above(T, str(path))
    except GeometryError as e:
        raise CaptureError(path, str(e).removeprefix(f"{path}: ")) from None


def with_given_table(scene, table_from_cam_file: str | Path | None):
    """``scene`` with the plane of ``table_from_cam_file`` (which wins over the capture's own), or
    unchanged when no file is named."""
    from dataclasses import replace

    if table_from_cam_file is None:
        return scene
    return replace(scene, camera=scene.camera.with_table(read_table_from_cam(table_from_cam_file)))


#: inlier colour of the pictures (BGR): magenta, which neither a wooden, a green nor a grey table has
INLIER_BGR = (230, 40, 230)
#: colours (BGR) of the plane candidates in a refusal's picture, candidate 1 first
CANDIDATE_BGR = ((230, 40, 230), (40, 220, 255), (255, 160, 30), (40, 40, 230), (60, 220, 60), (255, 255, 255))


def _tint(img: np.ndarray, mask: np.ndarray, bgr, alpha: float = 0.5) -> None:
    """Blend ``bgr`` into ``img`` (H, W, 3) float32 over ``mask`` (H, W) bool, and draw the mask's
    outline in full colour, 2 px (stays visible on a table of any colour)."""
    import cv2

    if not mask.any():
        return
    img[mask] = (1 - alpha) * img[mask] + alpha * np.asarray(bgr, np.float32)
    m = mask.astype(np.uint8)
    edge = cv2.morphologyEx(m, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
    img[edge] = np.asarray(bgr, np.float32)


def _write_png(img: np.ndarray, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial.png")
    from goalgrasp_data.safe_read import write_image

    write_image(tmp, img)                           # cv2.imwrite crashes on a path that is not UTF-8
    tmp.replace(path)


def plane_picture(scene, table_from_cam: np.ndarray, inliers_px: np.ndarray | None, path: str | Path,
                  max_height_m: float | None = None) -> None:
    """Write a PNG of the fit: left, the colour image with the plane's inliers in magenta (tinted,
    outlined) and the points more than 2 cm below the plane in red; right, the height above the
    plane of every depth pixel (metres, 0 .. ``max_height_m`` coloured, by default the 99th
    percentile of the heights within 5-50 cm; below the plane red, no reading black).
    ``inliers_px`` (H, W) bool or None."""
    import cv2

    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.geometry.transforms import transform_points

    H, W = scene.depth.shape
    pts, pix = backproject(scene.depth, scene.camera.K)
    h = np.full((H, W), np.nan, dtype=np.float64)
    h[pix[:, 1], pix[:, 0]] = transform_points(table_from_cam, pts)[:, 2]
    left = scene.rgb[..., ::-1].astype(np.float32).copy()
    below = np.nan_to_num(h, nan=0.0) < -0.02
    if inliers_px is not None:
        _tint(left, inliers_px, INLIER_BGR)
    left[below] = 0.4 * left[below] + 0.6 * np.array([40, 40, 230], np.float32)
    if max_height_m is None:
        up = h[np.nan_to_num(h, nan=0.0) > 0.005]
        max_height_m = float(np.clip(np.percentile(up, 99) if len(up) else 0.3, 0.05, 0.5))
    scaled = np.clip(np.nan_to_num(h, nan=0.0) / max_height_m, 0, 1)
    right = cv2.applyColorMap((255 * scaled).astype(np.uint8), cv2.COLORMAP_VIRIDIS).astype(np.float32)
    right[below] = (40, 40, 230)
    right[np.isnan(h)] = 0
    img = np.concatenate([left, right], axis=1).astype(np.uint8)
    _label(img, "inliers (magenta), below the plane (red)", (8, 20))
    _label(img, f"height above the plane, 0 .. {max_height_m:.2f} m", (W + 8, 20))
    _write_png(img, path)


def _label(img: np.ndarray, text: str, xy, colour=(255, 255, 255), scale: float = 0.5) -> None:
    """Text with a dark outline (readable on any background)."""
    import cv2

    cv2.putText(img, text, xy, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, xy, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def candidates_picture(scene, candidates, pixels: np.ndarray, path: str | Path, title: str = "") -> None:
    """Write a PNG of the plane candidates of a refusal: left, the colour image with each
    candidate's inliers in its colour (``CANDIDATE_BGR``, outlined) and its number at their
    centre; right, one line per candidate (its number, colour, points, what touches it and why it
    cannot be the support, ``PlaneCandidate.describe``). ``pixels`` (n, 2) int (u, v) are the
    pixels of the points the candidates' ``inliers`` (n,) index."""
    import cv2

    H, W = scene.depth.shape
    left = scene.rgb[..., ::-1].astype(np.float32).copy() * 0.7
    px = np.asarray(pixels)
    for i, c in enumerate(candidates):
        m = np.zeros((H, W), bool)
        p = px[np.asarray(c.inliers, bool)]
        m[p[:, 1], p[:, 0]] = True
        m = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        _tint(left, m, CANDIDATE_BGR[i % len(CANDIDATE_BGR)], alpha=0.6)
    img = np.concatenate([left, np.zeros((H, W, 3), np.float32)], axis=1).astype(np.uint8)
    for i, c in enumerate(candidates):
        p = px[np.asarray(c.inliers, bool)]
        if len(p):
            u, v = np.median(p, axis=0).astype(int)
            _label(img, f"#{i + 1}", (int(u) - 10, int(v) + 8), CANDIDATE_BGR[i % len(CANDIDATE_BGR)], 0.9)
    _label(img, title or "plane candidates: no clear table", (8, 20))
    y = 44
    for i, c in enumerate(candidates):
        words, line = c.describe(i).split(" "), ""
        for w in words:                                    # wrap to the panel's width
            if len(line) + len(w) > W // 8 and line:
                _label(img, line, (W + 8, y), CANDIDATE_BGR[i % len(CANDIDATE_BGR)], 0.42)
                y, line = y + 16, "   "
            line += w + " "
        _label(img, line, (W + 8, y), CANDIDATE_BGR[i % len(CANDIDATE_BGR)], 0.42)
        y += 24
    if not candidates:
        _label(img, "no large plane found", (W + 8, y))
    _write_png(img, path)


def write_table_into_capture(folder: str | Path, table_from_cam: np.ndarray) -> Path:
    """Write ``table_from_cam`` into ``folder/camera.json`` atomically (temporary file, then
    rename), keeping every other field; the result is read back and checked first."""
    import json
    import os

    from goalgrasp_data.scene.capture_io import read_camera

    path = Path(folder) / "camera.json"
    read_camera(path)                                   # refuses a damaged file before any write
    d = json.loads(path.read_text())
    d["table_from_cam"] = np.asarray(table_from_cam, dtype=np.float64).tolist()
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(json.dumps(d, indent=1))
    try:
        read_camera(tmp)
    except CaptureError:
        tmp.unlink()
        raise
    os.replace(tmp, path)
    return path
