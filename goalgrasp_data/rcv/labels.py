"""RCV label sets: 2D labels per view (front RGB, top, side) and per recursion level, turned into
ultralytics datasets (one per view) with ``data.yaml``.

The recursion (DESIGN.md, RCV; shared by label generation and inference, so both see the same
images): level 1 takes the frustum of the object's front-view 2D box (valid-depth pixels inside
it, in the table frame, without the table itself: points lower than ``TABLE_CLEAR_M``) and
renders its top and side views centred on the points; level k > 1 keeps the frustum points inside
the previous level's 3D box grown by ``GROW_M`` and renders views centred on that box. For
synthetic scenes the labels are the ground-truth amodal box projected into each view; the
"previous box" of level 2 is the ground truth jittered the way a detector errs, so the
detectors learn to correct it. Real captures get the same labels from the labelling tool, in
``labels.json`` (``schemas/labels/rcv_labels.v1.schema.json``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from goalgrasp_data.geometry.box3d import Box3D, box_corners, points_in_boxes
from goalgrasp_data.geometry.pointcloud import backproject, project_points
from goalgrasp_data.geometry.transforms import invert_rigid, rot_z, transform_points
from goalgrasp_data.outputs import prepare_out
from goalgrasp_data.rcv.crossview import box_to_view_aabb, box_to_view_obb, render_view, views_for_points

TABLE_CLEAR_M = 0.004
GROW_M = 0.02
#: objects rest on the table: a side-view box whose bottom is within this of it starts at z = 0
TABLE_SNAP_M = 0.03
LEVELS = 2
VIEW_SCALE_M = 0.002
VIEW_SIZE_PX = 256
LABEL_SCHEMA_VERSION = "1.1.0"


def read_labels_json(path: str | Path, classes=None, width: int | None = None, height: int | None = None,
                     check: bool = True) -> dict:
    """Read and check a capture's ``labels.json`` (schema ``labels/rcv_labels.v1``). The file is
    opened only if it is a regular file (a FIFO or a device is refused by name, never waited on:
    ``label_doc.read_regular_bytes``). A file that does not parse, holds a number that is not
    finite or too large, does not match the schema, has another major version or, with
    ``check``, fails the label validator (``label_doc.check_labels_doc``: with the ``classes``
    and the ``width`` x ``height`` pixel image when given) raises ``CaptureError`` naming the file
    and the field. ``check=False`` is for the labelling tool, which loads such a file so the user
    can fix it."""
    from goalgrasp_data.config_io import load_json_text
    from goalgrasp_data.errors import CaptureError, ConfigError
    from goalgrasp_data.rcv.label_doc import check_labels_doc, first_bad_number, read_regular_bytes
    from goalgrasp_data.schemas import validate_json

    path = Path(path)
    fix = "fix the file or move it away to start again"
    data = read_regular_bytes(path)
    try:
        doc = load_json_text(data.decode("utf-8"), where=str(path))
    except UnicodeDecodeError as e:
        raise CaptureError(path, f"not UTF-8 text (byte {e.start}); {fix}") from None
    except ConfigError as e:
        raise CaptureError(path, f"{str(e).removeprefix(f'{path}: ')}; {fix}") from e
    except ValueError as e:                          # an integer of more than 4300 digits
        raise CaptureError(path, f"not valid JSON ({str(e)[:120]}); {fix}") from None
    bad = first_bad_number(doc)
    if bad:
        raise CaptureError(path, f"{bad[0]}: {bad[1]}; fix that number, or move the file away to label the image again")
    problems = validate_json(doc, "labels/rcv_labels.v1")
    if problems:
        raise CaptureError(path, "; ".join(problems[:3]))
    if not str(doc["schema_version"]).startswith("1."):
        raise CaptureError(path, f"schema_version {doc['schema_version']} is not 1.x: upgrade gg-data")
    if check:
        problems = check_labels_doc(doc, classes, width, height)
        if problems:
            raise CaptureError(path, "; ".join(problems[:3]) + "; fix the labels in `gg-data label` (or in the file)")
    return doc


def read_capture_labels(dirs) -> tuple[dict, dict]:
    """The checked ``labels.json`` of capture folders ``dirs`` that have one (``read_labels_json``
    against the image size in each capture's ``camera.json``), ``{folder: doc}``, and the
    captures refused, ``{folder: why}``: a ``labels.json`` or ``gt.json`` that is not a regular
    file (a FIFO is named, never opened), or a ``labels.json`` that fails the label validator.
    One refused capture never stops the others."""
    from goalgrasp_data.errors import CaptureError
    from goalgrasp_data.rcv.label_doc import regular_or_absent
    from goalgrasp_data.scene.capture_io import read_camera

    docs, refused = {}, {}
    for d in dirs:
        d = Path(d)
        try:
            for name in ("labels.json", "gt.json"):
                why = regular_or_absent(d / name)
                if why:
                    raise CaptureError(d / name, f"{why}; only regular files are read: remove it, or put the file "
                                                 "itself in its place")
            lab = d / "labels.json"
            if lab.exists():
                cam = read_camera(d / "camera.json")
                docs[d] = read_labels_json(lab, width=cam.width, height=cam.height)
        except CaptureError as e:
            refused[d] = str(e)
    return docs, refused


def front_boxes(centers, sizes, Rs, camera, cam_from_table: np.ndarray) -> np.ndarray:
    """Amodal 2D boxes ``(m, 4)`` [u0, v0, u1, v1] (pixels, clipped to the image) of m table-frame
    3D boxes (``centers (m, 3)``, ``sizes (m, 3)`` metres, ``Rs (m, 3, 3)`` table_from_box) in the
    camera image (``cam_from_table`` (4, 4)); a row is NaN where its box is behind the camera or
    less than 2 px wide inside the image. Vectorised over boxes."""
    cor = box_corners(centers, sizes, Rs)                                  # (m, 8, 3)
    m = len(cor)
    uv, z = project_points(transform_points(cam_from_table, cor.reshape(-1, 3)), camera.K)
    uv, z = uv.reshape(m, 8, 2), z.reshape(m, 8)
    lim = np.array([camera.width - 1, camera.height - 1], float)
    lo = np.clip(uv.min(1), 0, lim)
    hi = np.clip(uv.max(1), 0, lim)
    out = np.concatenate([lo, hi], 1)
    bad = np.any(z <= 0, axis=1) | np.any(hi - lo < 2, axis=1) | ~np.isfinite(out).all(1)
    out[bad] = np.nan
    return out


def front_box(box_table: Box3D, camera, cam_from_table: np.ndarray) -> np.ndarray | None:
    """Amodal 2D box ``[u0, v0, u1, v1]`` (pixels) of a table-frame 3D box in the camera image,
    clipped to the image; None when the box is behind the camera or outside the image."""
    b = front_boxes(box_table.center[None], box_table.size[None], box_table.R[None], camera, cam_from_table)[0]
    return None if np.isnan(b).any() else b


#: a classifier crop is the square around the box's centre, this much larger than its longer side
CROP_MARGIN = 1.15
#: side (pixels) of the crop classifier's images
CROP_PX = 96
#: training crops per front box: the box as labelled, then copies with its centre and sides
#: jittered by a normal of this spread (fraction of the box size), like a detector's boxes
CROP_REPEATS = 3
CROP_JITTER = 0.06
#: grey of the padding where a crop leaves the image (ultralytics' letterbox grey)
CROP_PAD = 114


def square_crop(rgb: np.ndarray, box2d, size: int, margin: float = CROP_MARGIN) -> np.ndarray:
    """The classifier's input for a front box ``[u0, v0, u1, v1]`` (pixels): the square of side
    ``margin`` x the box's longer side around its centre, padded grey outside the image, resized
    to ``size`` x ``size`` (bilinear). (size, size, 3) uint8 RGB."""
    from PIL import Image

    u0, v0, u1, v1 = [float(x) for x in box2d]
    side = max(int(round(max(u1 - u0, v1 - v0) * margin)), 2)
    x0, y0 = int(round(0.5 * (u0 + u1) - side / 2)), int(round(0.5 * (v0 + v1) - side / 2))
    H, W = rgb.shape[:2]
    canvas = np.full((side, side, 3), CROP_PAD, np.uint8)
    ax0, ay0, ax1, ay1 = max(x0, 0), max(y0, 0), min(x0 + side, W), min(y0 + side, H)
    if ax1 > ax0 and ay1 > ay0:
        canvas[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = rgb[ay0:ay1, ax0:ax1, :3]
    return np.asarray(Image.fromarray(canvas).resize((size, size), Image.BILINEAR))


def jittered_crops(rgb: np.ndarray, box2d, rng: np.random.Generator, repeats: int = CROP_REPEATS,
                   size: int = CROP_PX) -> list[np.ndarray]:
    """Training crops of one front box ``[u0, v0, u1, v1]`` (pixels): the box itself, then
    ``repeats - 1`` copies with centre and sides jittered by ``CROP_JITTER`` of its size."""
    b = np.asarray(box2d, float)
    c, wh = 0.5 * (b[:2] + b[2:]), b[2:] - b[:2]
    out = [square_crop(rgb, b, size)]
    for j in rng.normal(0.0, CROP_JITTER, (repeats - 1, 4)):
        cc, hw = c + j[:2] * wh, 0.5 * wh * (1 + j[2:])
        out.append(square_crop(rgb, np.concatenate([cc - hw, cc + hw]), size))
    return out


def write_crop(root: Path, split: str, category: str, name: str, image: np.ndarray) -> str:
    """One crop of the crop classifier's set (ImageFolder layout ``root/{split}/{class}/NAME.png``);
    returns its path relative to ``root``."""
    from goalgrasp_data.safe_read import write_image

    d = root / split / category
    d.mkdir(parents=True, exist_ok=True)
    write_image(d / f"{name}.png", image[..., ::-1])     # safe_read: any bytes in the name
    return f"{split}/{category}/{name}.png"


def finish_crop_set(root: Path, written: list[str]) -> dict:
    """Close the crop set: a class with crops in only one split gets one copied into the other
    (ultralytics indexes each split's classes by their folders, so both must hold the same
    ones), and ``root/crops.txt`` lists every crop (hashed into the model's ``data_sha256``).
    Returns the crop counts per split."""
    by = {}
    for rel in written:
        sp, cat, _ = rel.split("/")
        by.setdefault(cat, {}).setdefault(sp, []).append(rel)
    for cat, sps in by.items():
        for sp, other in (("train", "val"), ("val", "train")):
            if sp not in sps:
                src = sps[other][0]
                dst = f"{sp}/{cat}/{Path(src).stem}_copy.png"
                (root / sp / cat).mkdir(parents=True, exist_ok=True)
                shutil.copyfile(root / src, root / dst)
                written.append(dst)
    # a capture's name may hold any bytes: written back as those bytes (surrogateescape)
    (root / "crops.txt").write_text("\n".join(sorted(written)) + "\n", errors="surrogateescape")
    return {sp: sum(r.startswith(sp + "/") for r in written) for sp in ("train", "val")}


def frustum_points(scene, box2d: np.ndarray, table_from_cam: np.ndarray):
    """Valid-depth points inside a front-view box: ``points (n, 3)`` table frame, metres, above
    the table, and their ``colours (n, 3)`` uint8 from the RGB image."""
    u0, v0, u1, v1 = [int(round(x)) for x in box2d]
    m = np.zeros(scene.depth.shape, bool)
    m[max(v0, 0):v1 + 1, max(u0, 0):u1 + 1] = True
    pts, px = backproject(scene.depth, scene.camera.K, mask=m)
    pts = transform_points(table_from_cam, pts)
    keep = pts[:, 2] >= TABLE_CLEAR_M
    return pts[keep], scene.rgb[px[keep, 1], px[keep, 0]]


def level_views(points, colours, table_from_cam, prev_box: Box3D | None):
    """The points and rendered top/side views of one recursion level (see the module docstring)."""
    if prev_box is not None:
        keep = points_in_boxes(points, [prev_box.center], [prev_box.size], [prev_box.R], margin=GROW_M)[:, 0]
        points, colours = points[keep], colours[keep]
        center = prev_box.center
    else:
        if len(points) == 0:
            return points, colours, None
        center = 0.5 * (points.min(0) + points.max(0))
    views = views_for_points(points, table_from_cam, VIEW_SCALE_M, VIEW_SIZE_PX, center)
    return points, colours, {k: render_view(points, colours, v) for k, v in views.items()}


def view_record(views: dict, prev_box: Box3D | None) -> dict:
    """The ``view`` record of one level in ``labels.json``: what re-renders exactly the image that was
    labelled (table-frame centre in metres, metres per pixel, canvas size, previous level's box)."""
    v = views["top"].view
    rec = {"center_table": v.center_table.tolist(), "scale_m": v.scale_m, "size_px": v.width}
    if prev_box is not None:
        rec["prev_box_table"] = prev_box.to_dict()
    return rec


def render_from_record(points, colours, table_from_cam, rec: dict) -> dict:
    """Re-render the top and side views a level was labelled in, from its ``view`` record
    (points (n, 3) table frame, metres; ``table_from_cam`` (4, 4)). Returns {view name: CrossView}."""
    if "prev_box_table" in rec:
        b = Box3D.from_dict(rec["prev_box_table"])
        keep = points_in_boxes(points, [b.center], [b.size], [b.R], margin=GROW_M)[:, 0]
        points, colours = points[keep], colours[keep]
    views = views_for_points(points, table_from_cam, float(rec["scale_m"]), int(rec["size_px"]),
                             np.asarray(rec["center_table"], float))
    return {k: render_view(points, colours, v) for k, v in views.items()}


def lift_level(level: dict, table_from_cam) -> Box3D:
    """The 3D box (yaw-only, table frame, metres) of one labelled level: its top view oriented box
    and side view box lifted with ``crossview.lift_box`` in the views its record describes."""
    from goalgrasp_data.rcv.crossview import lift_box

    rec = level["view"]
    views = views_for_points(np.zeros((0, 3)), table_from_cam, float(rec["scale_m"]), int(rec["size_px"]),
                             np.asarray(rec["center_table"], float))
    return lift_box(np.asarray(level["top"], float), np.asarray(level["side"], float), views["top"], views["side"],
                    table_snap_m=TABLE_SNAP_M)


def levels_for_box(points, colours, table_from_cam, box: Box3D, n_levels: int = LEVELS) -> list[dict]:
    """The level records a person would write when every box they draw is the projection of
    ``box`` (table frame, metres): level 1 in the frustum views, level k > 1 in the views around
    the box lifted at level k - 1. Used for model pre-labels and ground-truth label files."""
    from types import SimpleNamespace

    levels, prev = [], None
    for _ in range(n_levels):
        # the canvases of ``level_views`` without rendering them: a record and two projections need
        # only the views' geometry (the same centre, scale and size, so the same records)
        if prev is not None:
            center = prev.center
        elif len(points):
            center = 0.5 * (points.min(0) + points.max(0))
        else:
            break
        ortho = views_for_points(points, table_from_cam, VIEW_SCALE_M, VIEW_SIZE_PX, center)
        views = {k: SimpleNamespace(view=v) for k, v in ortho.items()}
        levels.append({"view": view_record(views, prev), "top": box_to_view_obb(box, views["top"].view).tolist(),
                       "side": box_to_view_aabb(box, views["side"].view).tolist()})
        prev = lift_level(levels[-1], table_from_cam)
    return levels


def samples_from_labels(scene, doc: dict, categories: list[str], source: str = "labels.json") -> list[Sample]:
    """Training samples of one capture from its ``labels.json`` document (what the labelling tool
    wrote): the RGB image with every object's front box, and each labelled level's top and side
    views re-rendered from their records with the boxes drawn in them."""
    T = scene.camera.table_from_cam
    if T is None:
        from goalgrasp_data.scene.points import table_from_cam_of
        T = table_from_cam_of(scene)
    out, front = [], []
    for o in doc.get("objects", []):
        if o["category"] not in categories:
            raise ValueError(f"{source}: object {o['id']} has category {o['category']!r}, which is not one of the "
                             f"label set's classes {categories}; fix the label or add the category to the catalogue")
        cls = categories.index(o["category"])
        b2 = np.asarray(o["front"], float)
        front.append((cls, b2))
        if not o.get("levels"):
            continue
        pts, cols = frustum_points(scene, b2, T)
        for k, lev in enumerate(o["levels"], start=1):
            views = render_from_record(pts, cols, T, lev["view"])
            tag = f"{scene.name}_o{o['id']}_L{k}"
            out.append(Sample("top", tag, views["top"].image, cls, np.asarray(lev["top"], float)))
            out.append(Sample("side", tag, views["side"].image, cls, np.asarray(lev["side"], float)))
    if front:
        out += [Sample("front", scene.name, scene.rgb, c, b) for c, b in front]
    return out


def jitter_box(box: Box3D, rng: np.random.Generator) -> Box3D:
    """A ground-truth box disturbed like a detector's estimate: 1.5 cm centre, 15 % size, 10 deg yaw."""
    c = box.center + np.r_[rng.normal(0, 0.015, 2), rng.normal(0, 0.008)]
    s = box.size * np.exp(rng.normal(0, 0.15, 3))
    R = rot_z(rng.normal(0, np.deg2rad(10))) @ box.R
    return Box3D(c, s, R)


@dataclass
class Sample:
    """One training image: ``view`` (front | top | side), its image, class index and label
    (front / side: ``[u0, v0, u1, v1]``; top: ``[cu, cv, w, h, angle]``), pixels."""

    view: str
    name: str
    image: np.ndarray
    cls: int
    label: np.ndarray


def gt_samples(scene, categories: list[str], rng: np.random.Generator, min_visible: float = 0.1) -> list[Sample]:
    """Training samples of one synthetic scene from its ground truth: one front image with all
    objects' amodal boxes, and per object and level a top and a side view with its projected box."""
    T = scene.camera.table_from_cam
    cam_from_table = invert_rigid(T)
    out = []
    front = []
    for o in scene.gt.objects:
        b2 = front_box(o.box_table, scene.camera, cam_from_table)
        if b2 is None or o.visible_fraction < min_visible:
            continue
        cls = categories.index(o.category)
        front.append((cls, b2))
        pts, cols = frustum_points(scene, b2, T)
        prev = None
        for level in range(1, LEVELS + 1):
            _, _, views = level_views(pts, cols, T, prev)
            if views is None:
                break
            tag = f"{scene.name}_o{o.object_id}_L{level}"
            out.append(Sample("top", tag, views["top"].image, cls, box_to_view_obb(o.box_table, views["top"].view)))
            out.append(Sample("side", tag, views["side"].image, cls, box_to_view_aabb(o.box_table, views["side"].view)))
            prev = jitter_box(o.box_table, rng)
    if front:
        out += [Sample("front", scene.name, scene.rgb, c, b) for c, b in front]
    return out


def _obb_corners(obb: np.ndarray) -> np.ndarray:
    cu, cv, w, h, a = obb
    d1 = 0.5 * w * np.array([np.cos(a), np.sin(a)])
    d2 = 0.5 * h * np.array([-np.sin(a), np.cos(a)])
    return np.array([[cu, cv]]) + np.array([d1 + d2, -d1 + d2, -d1 - d2, d1 - d2])


def yolo_line(s: Sample, width: int, height: int) -> str:
    """The ultralytics label line: detect ``cls cx cy w h`` or OBB ``cls x1 y1 ... x4 y4``,
    normalised to [0, 1] by the image size."""
    if s.view == "top":
        c = np.clip(_obb_corners(s.label) / [width, height], 0, 1)
        return f"{s.cls} " + " ".join(f"{x:.6f}" for x in c.ravel())
    u0, v0, u1, v1 = np.clip(np.asarray(s.label, float), 0, [width, height, width, height])
    return f"{s.cls} {(u0 + u1) / 2 / width:.6f} {(v0 + v1) / 2 / height:.6f} {(u1 - u0) / width:.6f} {(v1 - v0) / height:.6f}"


def size_prior(sizes: dict[str, list]) -> dict:
    """Per class, the statistics of its 3D box sizes (metres) sorted large to small (so the object's
    pose does not matter): ``log_mean`` and ``log_std`` (3,) of the log sizes, and ``n``. RCV's class
    vote uses them (``rcv.detect.size_likelihood``)."""
    out = {}
    for c, ss in sorted(sizes.items()):
        L = np.log(np.sort(np.maximum(np.asarray(ss, float).reshape(-1, 3), 1e-4), axis=1)[:, ::-1])
        out[c] = {"log_mean": np.round(L.mean(0), 5).tolist(), "log_std": np.round(L.std(0), 5).tolist(), "n": len(L)}
    return out


#: fewer labelled captures than this and ``write_label_set`` warns: the validation split (at least
#: what ``include`` may say of a folder's labelled images (``label_selection``)
INCLUDE_CHOICES = ("done", "all")


def label_selection(doc: dict, include: str = "done") -> tuple[bool, list[str]]:
    """The one definition of a labelled image, shared by ``gg-data rcv labels``, ``label-export``
    and the labelling page: a ``labels.json`` document counts when the user marked the image done
    (its ``reviewed`` flag, key ``r``); with ``include="all"`` also when it holds an object but is
    not done yet (an empty image counts only when done: a true negative). Returns (taken, notes):
    why it is skipped, or, when taken, each object that lacks some of its ``LEVELS`` levels (its
    front box is used, the cross views of its missing levels are not)."""
    if include not in INCLUDE_CHOICES:
        raise ValueError(f"include must be one of {INCLUDE_CHOICES}, got {include!r}")
    objs = [o for o in doc.get("objects", []) if isinstance(o, dict)]
    if not doc.get("reviewed") and (include == "done" or not objs):
        return False, [f"not marked done ({len(objs)} object(s)); mark it done in `gg-data label` (key r)"
                       + (" or pass --include all" if objs and include == "done" else "")]
    notes = [f"object {o.get('id')} ({o.get('category')}): {len(o.get('levels', []))} of {LEVELS} levels, so its "
             "front box is used and the cross views of its missing levels are not"
             for o in objs if len(o.get("levels", [])) < LEVELS]
    return True, notes


#: one capture, ``val_fraction`` of them) is too small for its metrics to say much
FEW_CAPTURES = 10


def capture_folders(folder: str | Path) -> list[Path]:
    """The capture folders of ``folder`` (sorted): its direct sub-folders holding ``camera.json``
    (our layout, ``schemas/capture/README.md``), whatever their names; hidden ones skipped. The
    labelling tool lists the same folders."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and (p / "camera.json").is_file())


def is_labelled(capture: Path) -> bool:
    """Whether a capture has labels RCV training reads: ``labels.json`` (the labelling tool's)
    or ``gt.json`` (a synthetic scene's ground truth). Whatever kind of file they are: a
    ``labels.json`` that is a FIFO counts, so that ``read_capture_labels`` refuses it by name."""
    return any((Path(capture) / n).exists() or (Path(capture) / n).is_symlink() for n in ("labels.json", "gt.json"))


def labelled_captures(folder: str | Path) -> tuple[list[Path], list[Path]]:
    """(labelled, unlabelled) capture folders of ``folder`` (``capture_folders``, ``is_labelled``).
    Raises ``ConfigError`` naming the folder when it holds no capture, or no labelled one."""
    from goalgrasp_data.errors import ConfigError

    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: not a folder of captures")
    caps = capture_folders(folder)
    if not caps:
        hint = (" (it is itself a capture: give the folder that holds it)" if (folder / "camera.json").is_file()
                else "")
        raise ConfigError(f"{folder}: no capture folders (sub-folders holding camera.json, see "
                          f"schemas/capture/README.md){hint}; import captures with `gg-data import` or make "
                          "scenes with `gg-data synth`")
    lab = [c for c in caps if is_labelled(c)]
    if not lab:
        raise ConfigError(f"{folder}: none of its {len(caps)} captures is labelled (no labels.json or gt.json); "
                          f"label them with `gg-data label {folder}`")
    return lab, [c for c in caps if c not in lab]


def split_captures(n: int, seed: int, val_fraction: float) -> tuple[list[str], list[str]]:
    """The split (``"train"`` / ``"val"``) of n labelled captures, and warnings. Each capture goes
    to val with probability ``val_fraction`` (seeded by (seed, index)); then, so that neither
    split is empty, one capture (picked by the seed) moves to val when none went there, or to
    train when all did. Fewer than ``FEW_CAPTURES`` captures give a warning. One capture is an
    error: it cannot be both the training and the validation data."""
    from goalgrasp_data.errors import ConfigError

    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError(f"--val-fraction {val_fraction} must be in [0, 1)")
    if n < 2:
        raise ConfigError(f"{n} labelled capture(s): training needs at least 2, one of them for validation "
                          "(the split is by capture); label another capture")
    split = ["val" if np.random.default_rng([seed, i]).random() < val_fraction else "train" for i in range(n)]
    pick = int(np.random.default_rng([seed, n]).integers(n))
    if "val" not in split:
        split[pick] = "val"
    elif "train" not in split:
        split[pick] = "train"
    warnings = []
    if n < FEW_CAPTURES:
        n_val = split.count("val")
        warnings.append(f"only {n} labelled captures: {n - n_val} for training, {n_val} for validation; the "
                        f"validation metrics rest on {n_val} capture(s). Label {FEW_CAPTURES} or more")
    return split, warnings


def write_label_set(scene_dirs: list[Path], out: str | Path, categories: list[str], seed: int = 0,
                    val_fraction: float = 0.2, catalogue=None, catalogue_file: str | Path | None = None,
                    overwrite: bool = False, inputs=(), include: str = "done") -> dict:
    """Write one ultralytics dataset per view under ``out/{front,top,side}/`` (``images/{train,val}``,
    ``labels/{train,val}``, ``data.yaml`` with absolute paths) from synthetic scenes' ground truth
    or each capture's ``labels.json`` (which wins where a capture has both), and the crop
    classifier's set of front-box crops under ``out/classify/`` (``write_crop``, ``finish_crop_set``).
    ``categories`` are the class names in index order (``Catalogue.names()``); ``catalogue``
    (a ``Catalogue``, optional) is recorded in the manifest and ``catalogue_file`` named in errors.
    Captures without labels are skipped and counted (``unlabelled``); a ``labels.json`` counts as
    ``label_selection`` says (``include``: done images, or ``all``), every capture it skips and
    every object lacking levels named in the ``warnings`` (``skipped``: {capture: why}). Captures are split by
    ``split_captures`` (neither split empty); a view whose images all landed in one split
    validates on its training images, with a warning. A label whose category is not in
    ``categories`` raises ``ConfigError`` naming the capture, the object and the catalogue.
    Returns the manifest (also ``out/labels.json``), with its ``warnings``."""
    from goalgrasp_data.safe_read import write_image
    import yaml

    from goalgrasp_data.scene.capture_io import read_capture

    from goalgrasp_data.errors import ConfigError

    out = Path(out)
    categories = list(categories)
    where = str(catalogue_file) if catalogue_file is not None else "the catalogue"
    dirs = sorted(Path(d) for d in scene_dirs)
    labelled = [d for d in dirs if is_labelled(d)]
    unlabelled = len(dirs) - len(labelled)
    docs, refused = read_capture_labels(labelled)         # a bad labels.json skips its capture, named
    notes = []
    for d, doc in sorted(docs.items()):                   # the one definition of a labelled image
        taken, why = label_selection(doc, include)
        if not taken:
            refused[d] = why[0]
        else:
            notes += [f"{d.name}: {w}" for w in why]
    labelled = [d for d in labelled if d not in refused]
    if refused and len(labelled) < 2:
        raise ConfigError("; ".join(f"skipped {d.name}: {why}" for d, why in sorted(refused.items()))
                          + f" ({len(labelled)} capture(s) left to train on)")
    splits, warnings = split_captures(len(labelled), seed, val_fraction)
    warnings += [f"skipped {d.name}: {why}" for d, why in sorted(refused.items())] + notes
    staged = prepare_out(out, command="rcv labels", inputs=[*dirs, *inputs, catalogue_file],
                         walks=[*dirs, *inputs], overwrite=overwrite)
    tmp = staged.path
    counts: dict = {}
    sizes: dict[str, list] = {}
    crops: list[str] = []
    for i, (d, split) in enumerate(zip(labelled, splits, strict=True)):
        scene = read_capture(d)
        rng = np.random.default_rng([seed, i, 1])
        by_image: dict = {}
        lab = d / "labels.json"
        doc = docs.get(d)
        if doc is not None:
            objs = [(o["id"], o["category"]) for o in doc.get("objects", [])]
            src = lab
        else:
            objs = [(o.object_id, o.category) for o in scene.gt.objects if o.visible_fraction >= 0.1]
            src = d / "gt.json"
        for oid, cat in objs:
            if cat not in categories:
                staged.discard()
                raise ConfigError(f"{src}: object {oid} has category {cat!r}, which is not in {where} "
                                  f"(its classes: {', '.join(categories)}); add the class to the catalogue and "
                                  "pass it with --catalogue, or fix the label")
        if doc is not None:
            samples = samples_from_labels(scene, doc, categories, str(lab))
            for o in doc["objects"]:
                if "box_table" in o:
                    sizes.setdefault(o["category"], []).append(o["box_table"]["size"])
        else:
            samples = gt_samples(scene, categories, rng)
            for o in scene.gt.objects:
                if o.visible_fraction >= 0.1:
                    sizes.setdefault(o.category, []).append(o.box_table.size.tolist())
        crop_rng = np.random.default_rng([seed, i, 2])
        for k, s in enumerate(samples):
            by_image.setdefault((s.view, s.name), []).append(s)
            if s.view == "front":
                crops += [write_crop(tmp / "classify", split, categories[s.cls], f"{s.name}_{k}_{r}", im)
                          for r, im in enumerate(jittered_crops(s.image, s.label, crop_rng))]
        for (view, name), ss in by_image.items():
            img_dir, lab_dir = tmp / view / "images" / split, tmp / view / "labels" / split
            img_dir.mkdir(parents=True, exist_ok=True)
            lab_dir.mkdir(parents=True, exist_ok=True)
            img = ss[0].image
            write_image(img_dir / f"{name}.png", img[..., ::-1])     # safe_read: any bytes in the name
            (lab_dir / f"{name}.txt").write_text("\n".join(yolo_line(s, img.shape[1], img.shape[0]) for s in ss) + "\n")
            counts.setdefault(view, {"train": 0, "val": 0})[split] += 1
    if crops:
        counts["classify"] = finish_crop_set(tmp / "classify", crops)
    for view in [v for v in counts if v != "classify"]:
        c = counts[view]
        parts = {sp: f"images/{sp}" for sp in ("train", "val")}
        if not c["val"] or not c["train"]:
            have = "train" if c["train"] else "val"
            parts = {"train": f"images/{have}", "val": f"images/{have}"}
            warnings.append(f"the {view} view has {c[have]} image(s), all in the {have} split (the captures of the "
                            f"other split have no {view} labels); it validates on the images it trains on")
        data = {"path": str((out / view).resolve()), **parts, "names": dict(enumerate(categories))}
        try:
            data["path"].encode("utf-8")
        except UnicodeEncodeError:      # YAML text cannot hold a name that is not UTF-8: train/val resolve
            del data["path"]            # against data.yaml's own folder (rcv train reads neither path: nor download:)
        (tmp / view / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    manifest = {"schema_version": LABEL_SCHEMA_VERSION, "views": sorted(counts), "classes": categories,
                "images": counts, "levels": LEVELS, "view_scale_m": VIEW_SCALE_M, "view_size_px": VIEW_SIZE_PX,
                "table_clear_m": TABLE_CLEAR_M, "grow_m": GROW_M, "seed": seed, "scenes": len(labelled),
                "unlabelled": unlabelled, "splits": {"train": splits.count("train"), "val": splits.count("val")},
                "size_prior": size_prior(sizes), "warnings": warnings, "include": include,
                "skipped": {d.name: why for d, why in sorted(refused.items())}}
    if catalogue is not None:
        manifest["catalogue"] = catalogue.record()
    (tmp / "labels.json").write_text(json.dumps(manifest, indent=1))
    staged.commit()
    return manifest


def labels_json_from_gt(scene, rng: np.random.Generator, min_visible: float = 0.1) -> dict:
    """The ``labels.json`` record (schema ``labels/rcv_labels.v1``) of a synthetic scene's ground
    truth: what a person would draw with the labelling tool, at every recursion level."""
    T = scene.camera.table_from_cam
    cam_from_table = invert_rigid(T)
    objs = []
    for o in scene.gt.objects:
        b2 = front_box(o.box_table, scene.camera, cam_from_table)
        if b2 is None or o.visible_fraction < min_visible:
            continue
        pts, cols = frustum_points(scene, b2, T)
        levels, prev = [], None
        for _ in range(LEVELS):
            _, _, views = level_views(pts, cols, T, prev)
            if views is None:
                break
            levels.append({"view": view_record(views, prev), "top": box_to_view_obb(o.box_table, views["top"].view).tolist(),
                           "side": box_to_view_aabb(o.box_table, views["side"].view).tolist()})
            prev = jitter_box(o.box_table, rng)
        objs.append({"id": o.object_id, "category": o.category, "source": "ground_truth",
                     "front": b2.tolist(), "levels": levels})
    return {"schema_version": LABEL_SCHEMA_VERSION, "image": "rgb.png", "reviewed": True, "objects": objs}
