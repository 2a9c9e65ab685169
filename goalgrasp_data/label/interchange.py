"""YOLO (ultralytics ``data.yaml`` layout) and COCO import and export of the RGB labels, so a team
can label front boxes in CVAT, Label Studio or X-AnyLabeling and bring them in (or train a
detector on ours).

Pixel convention (the same as ``rcv.labels.yolo_line``, which RCV trains on): a front box
``[u0, v0, u1, v1]`` maps to YOLO ``cx = (u0 + u1) / 2 / W``, ``w = (u1 - u0) / W`` (likewise v
with H) and to COCO ``bbox = [u0, v0, u1 - u0, v1 - v0]``; import is the exact inverse.

Import rule: an imported box that matches an object already on the image (same class, 2D IoU
>= ``SAME_IOU``) is skipped; the others are added with ``source = human`` and no levels (the
cross views are labelled in the tool). Images are matched to captures by name: a file
``<capture>.png`` / ``<capture>.txt`` or a path ``.../<capture>/rgb.png``.

An import is all or nothing: boxes are clipped to their image, then every imported box and
every resulting document must pass the label validator (``rcv.label_doc``, the one saves use:
finite, positive area, inside the image, bounded ids and counts); the first problem refuses the
whole import, naming the file and line (or annotation), before anything is written, and the
documents are then saved together (``LabelStore.write_many``). A capture folder that is a link
is never followed: its files are left out and the capture is named under ``refused``; the
other captures are imported. The exports skip (and name) a capture whose ``labels.json`` fails
the validator.
"""

from __future__ import annotations

import json
import shutil
import time
import zlib
from pathlib import Path, PurePosixPath

import numpy as np

from goalgrasp_data.config_io import load_json_text
from goalgrasp_data.errors import ConfigError, GGDataError
from goalgrasp_data.label.document import check_doc, next_id
from goalgrasp_data.outputs import prepare_out
from goalgrasp_data.rcv.detect import iou_xyxy
from goalgrasp_data.rcv.label_doc import check_labels_doc, read_regular_bytes

SAME_IOU = 0.7


class LabelImportError(GGDataError, ValueError):
    """An import file that cannot be read; the message names the file (and line) and the fix."""


class LabelTooLarge(LabelImportError):
    """An import over the per-image object limit (HTTP 413)."""


def _norm(name: str) -> str:
    return str(name).strip().lower().replace(" ", "_").replace("-", "_")


def class_map(names, classes: list[str], source: str) -> dict:
    """Foreign class index or name -> our class name (matched case- and separator-insensitively)."""
    ours = {_norm(c): c for c in classes}
    items = names.items() if isinstance(names, dict) else enumerate(names)
    out, unknown = {}, []
    for k, n in items:
        if _norm(n) in ours:
            out[k] = ours[_norm(n)]
        else:
            unknown.append(str(n))
    if unknown:
        raise LabelImportError(f"{source}: classes {unknown} are not in the catalogue {classes}; rename them or add "
                           f"the categories to pipelines/categories.yaml")
    return out


def split_of(cid: str, val_fraction: float) -> str:
    """``train`` or ``val`` by a hash of the capture id (stable across runs and machines)."""
    return "val" if (zlib.crc32(cid.encode()) % 10000) < val_fraction * 10000 else "train"


def _export_image(store, cid: str, doc: dict, skipped: dict, classes: list[str]):
    """The resolved image file of an exported capture and its decoded array, or None after
    noting in ``skipped`` why it cannot be exported (a link out of the root, an image that does
    not decode, a ``labels.json`` that fails the label validator against this image and
    ``classes``, e.g. a hand-edited box of negative width): one bad capture never stops the
    export of the others."""
    from goalgrasp_data.safe_read import read_image

    try:
        src = store.file(cid, doc.get("image", "rgb.png"))
    except GGDataError as e:
        skipped[cid] = str(e)
        return None, None
    try:                        # bytes read by Python, size checked from the header (no path reaches OpenCV)
        img = read_image(src)
    except GGDataError as e:
        skipped[cid] = f"{store.rel(src)}: image cannot be exported: {getattr(e, 'problem', e)}"
        return None, None
    problems = check_doc(doc, classes, img.shape[1], img.shape[0])
    if problems:
        skipped[cid] = f"{cid}/labels.json: " + "; ".join(problems[:3]) + "; fix the labels in the tool"
        return None, None
    return src, img


def export_yolo(store, docs: dict[str, dict], classes: list[str], out: Path, val_fraction: float = 0.2,
                overwrite: bool = False, inputs=()) -> dict:
    """Write an ultralytics detection dataset of the RGB labels of ``docs`` (the caller picks
    them: ``document.export_docs``): ``images/{train,val}/<capture>.<ext>``, ``labels/{train,val}/
    <capture>.txt`` (``cls cx cy w h``, normalised) and ``data.yaml`` (absolute ``path``, as
    ultralytics resolves it; left out for a folder whose name is not UTF-8, which YAML text cannot
    hold: ultralytics then resolves against the data.yaml's folder). An image with no objects is
    a true negative (an empty label file). When no image falls in val, ``val`` points at the train images. Atomic: the folder appears
    whole (``outputs.prepare_out``: an existing ``out`` is replaced only when it is an unchanged
    export, or with ``overwrite``; never one that is, holds or lies in one of ``inputs``). Returns
    counts and ``skipped`` {capture: why} for images that could not be exported."""
    import yaml

    out = Path(out)
    staged = prepare_out(out, command="label-export", inputs=inputs, walks=inputs, overwrite=overwrite)
    tmp = staged.path
    counts = {"train": 0, "val": 0, "objects": 0}
    skipped: dict[str, str] = {}
    for cid, doc in sorted(docs.items()):
        src, img = _export_image(store, cid, doc, skipped, classes)
        if src is None:
            continue
        split = split_of(cid, val_fraction)
        H, W = img.shape[:2]
        (tmp / "images" / split).mkdir(parents=True, exist_ok=True)
        (tmp / "labels" / split).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, tmp / "images" / split / f"{cid}{Path(doc.get('image', 'rgb.png')).suffix}")
        lines = []
        for o in doc.get("objects", []):
            u0, v0, u1, v1 = np.clip(np.asarray(o["front"], float), 0, [W, H, W, H])
            lines.append(f"{classes.index(o['category'])} {(u0 + u1) / 2 / W:.6f} {(v0 + v1) / 2 / H:.6f} "
                         f"{(u1 - u0) / W:.6f} {(v1 - v0) / H:.6f}")
        (tmp / "labels" / split / f"{cid}.txt").write_text("".join(l + "\n" for l in lines))
        counts[split] += 1
        counts["objects"] += len(lines)
    # a small set can leave val empty: then val is the train images (ultralytics needs one)
    val = "images/val" if counts["val"] else "images/train"
    # ultralytics resolves train/val against path:, or without it against the data.yaml's folder;
    # a folder named with bytes that are not UTF-8 cannot be written as YAML text, so it is left out
    root = str(out.resolve())
    data = {**({"path": root} if _utf8(root) else {}), "train": "images/train", "val": val,
            "names": dict(enumerate(classes))}
    (tmp / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    staged.commit()
    return {**counts, "images": counts["train"] + counts["val"], "skipped": skipped}


def _utf8(text: str) -> bool:
    """Whether ``text`` (a path) is valid UTF-8 (a name read with other bytes holds surrogates)."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def export_coco(store, docs: dict[str, dict], classes: list[str], out: Path, overwrite: bool = False,
                inputs=()) -> dict:
    """Write a COCO detection file of the RGB labels of ``docs`` (the same images as
    ``export_yolo`` takes; ``file_name = <capture>/<image>``, category ids 1..K in catalogue
    order, ``bbox = [u0, v0, w, h]`` pixels). Atomic. Returns counts and ``skipped``."""
    images, anns = [], []
    skipped: dict[str, str] = {}
    for cid, doc in sorted(docs.items()):
        src, img = _export_image(store, cid, doc, skipped, classes)
        if src is None:
            continue
        i = len(images) + 1
        images.append({"id": i, "file_name": f"{cid}/{doc.get('image', 'rgb.png')}", "width": int(img.shape[1]), "height": int(img.shape[0])})
        for o in doc.get("objects", []):
            u0, v0, u1, v1 = [float(x) for x in o["front"]]
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": classes.index(o["category"]) + 1,
                         "bbox": [u0, v0, u1 - u0, v1 - v0], "area": (u1 - u0) * (v1 - v0), "iscrowd": 0,
                         "attributes": {"source": o.get("source", "human"), **({"score": o["score"]} if "score" in o else {})}})
    data = {"info": {"description": "goalgrasp-data RGB labels", "date_created": time.strftime("%Y-%m-%dT%H:%M:%S")},
            "images": images, "annotations": anns,
            "categories": [{"id": k + 1, "name": c, "supercategory": "object"} for k, c in enumerate(classes)]}
    with prepare_out(Path(out), command="label-export", inputs=inputs, overwrite=overwrite, kind="file") as tmp:
        tmp.write_text(json.dumps(data, indent=1))
    return {"images": len(images), "objects": len(anns), "skipped": skipped}


def merge_boxes(doc: dict, boxes: list[tuple]) -> tuple[dict, int, int]:
    """Add imported ``(category, [u0, v0, u1, v1], ...)`` boxes (pixels) to a label document by the
    import rule (module docstring). Returns the new document, how many were added and skipped."""
    doc = json.loads(json.dumps(doc))
    added = skipped = 0
    for cat, b, *_ in boxes:
        if any(o["category"] == cat and iou_xyxy(np.array([o["front"]], float), np.array([b], float))[0, 0] >= SAME_IOU
               for o in doc["objects"]):
            skipped += 1
            continue
        doc["objects"].append({"id": next_id(doc), "category": cat, "source": "human",
                               "front": [round(float(x), 2) for x in b], "levels": []})
        added += 1
    return doc, added, skipped


def capture_of(name: str, captures: set[str]) -> str | None:
    """The capture an imported image or label file belongs to (module docstring), or None."""
    p = PurePosixPath(str(name).replace("\\", "/"))
    if p.stem in captures:
        return p.stem
    if p.parent.name in captures:
        return p.parent.name
    return None


def image_sizes(store, refused: dict | None = None) -> dict[str, tuple[int, int]]:
    """``{capture: (W, H)}`` pixels of every capture that can be read, from its ``camera.json``
    (no image decoding). A capture that cannot (a folder that is a link, a file linked out of
    the root, a bad ``camera.json``) is left out and named in ``refused`` ({capture: why})."""
    from goalgrasp_data.scene.capture_io import read_camera

    out = {}
    for cid in store.captures():
        try:
            cam = read_camera(store.folder(cid) / "camera.json")
        except GGDataError as e:
            if refused is not None:
                refused[cid] = str(e).replace(str(store.root.parent) + "/", "")
            continue
        out[cid] = (cam.width, cam.height)
    return out


def _finite(vals, where: str) -> None:
    if not np.isfinite(np.asarray(vals, float)).all():
        raise LabelImportError(f"{where}: {vals} holds a number that is not finite (NaN or infinite); nothing was "
                               "imported")


def parse_yolo(files: dict[str, str], classes: list[str], sizes: dict[str, tuple[int, int]]) -> tuple[dict, list[str]]:
    """YOLO label files ``{name: text}`` (with ``data.yaml`` for the class names) -> ``{capture:
    [(category, box px)]}`` and the names that match no capture. Detection lines ``cls cx cy w h``;
    polygon lines (segmentation or OBB exports) become their bounding box. ``sizes`` maps each
    capture to its image ``(W, H)``."""
    from goalgrasp_data.config_io import load_yaml_text

    yamls = [n for n in files if PurePosixPath(n).name in ("data.yaml", "dataset.yaml", "data.yml")]
    if not yamls:
        raise LabelImportError("YOLO import: no data.yaml among the files; it names the classes (ultralytics layout)")
    try:
        data = load_yaml_text(files[yamls[0]], where=yamls[0])
        names = data["names"]
    except ConfigError as e:
        raise LabelImportError(str(e)) from None
    except (KeyError, TypeError) as e:
        raise LabelImportError(f"{yamls[0]}: not an ultralytics data.yaml with 'names' ({e})") from None
    cmap = class_map(names, classes, yamls[0])
    cmap = {int(k): v for k, v in cmap.items()}
    out, unmatched = {}, []
    for name, text in sorted(files.items()):
        if not name.endswith(".txt") or PurePosixPath(name).name in ("classes.txt", "train.txt", "val.txt", "test.txt"):
            continue
        cid = capture_of(name, set(sizes))
        if cid is None:
            unmatched.append(name)
            continue
        W, H = sizes[cid]
        for ln, line in enumerate(text.splitlines(), start=1):
            parts = line.split()
            if not parts:
                continue
            try:
                vals = [float(x) for x in parts]
            except ValueError:
                raise LabelImportError(f"{name}:{ln}: not numbers: {line[:120]!r}") from None
            _finite(vals, f"{name}:{ln}")
            if vals[0] != int(vals[0]):
                raise LabelImportError(f"{name}:{ln}: class {vals[0]} is not a whole number")
            k = int(vals[0])
            if k not in cmap:
                raise LabelImportError(f"{name}:{ln}: class {k} is not in data.yaml names")
            c = vals[1:]
            if len(c) == 4:
                cx, cy, w, h = c
                u0, u1, v0, v1 = (cx - w / 2) * W, (cx + w / 2) * W, (cy - h / 2) * H, (cy + h / 2) * H
            elif len(c) >= 6 and len(c) % 2 == 0:
                xy = np.asarray(c).reshape(-1, 2) * [W, H]
                (u0, v0), (u1, v1) = xy.min(0), xy.max(0)
            else:
                raise LabelImportError(f"{name}:{ln}: expected 'cls cx cy w h' or a polygon, got {len(parts)} values")
            if min(c) < -0.01 or max(c) > 1.01:
                raise LabelImportError(f"{name}:{ln}: coordinates must be normalised to [0, 1]")
            if not (u1 > u0 and v1 > v0):
                raise LabelImportError(f"{name}:{ln}: the box has no area (width and height must be positive); "
                                       "nothing was imported")
            out.setdefault(cid, []).append((cmap[k], [u0, v0, u1, v1], f"{name}:{ln}"))
    return out, unmatched


def parse_coco(text: str, classes: list[str], captures: set[str], source: str = "COCO file") -> tuple[dict, list[str]]:
    """A COCO detection file -> ``{capture: [(category, box px)]}`` and the image names that match
    no capture. ``bbox = [x, y, w, h]`` pixels (module docstring)."""
    try:
        data = load_json_text(text, where=source)
        cats = {c["id"]: c["name"] for c in data["categories"]}
        images = {im["id"]: im["file_name"] for im in data["images"]}
        anns = data.get("annotations", [])
    except ConfigError as e:
        raise LabelImportError(str(e)) from None
    except (KeyError, TypeError) as e:
        raise LabelImportError(f"{source}: not a COCO detection file ({type(e).__name__}: {e}); it needs images, "
                           f"categories and annotations") from None
    cmap = class_map(cats, classes, source)
    out, unmatched = {}, set()
    for i, a in enumerate(anns):
        try:
            x, y, w, h = [float(v) for v in a["bbox"]]
            fname = images[a["image_id"]]
            cat = cmap[a["category_id"]]
        except (KeyError, TypeError, ValueError, OverflowError) as e:
            raise LabelImportError(f"{source}: annotations[{i}] is malformed ({type(e).__name__}: {e})") from None
        where = f"{source}: annotations[{i}]"
        _finite([x, y, w, h, x + w, y + h], f"{where}/bbox")
        if not (w > 0 and h > 0):
            raise LabelImportError(f"{where}/bbox: {[x, y, w, h]} has no area (width and height must be positive); "
                                   "nothing was imported")
        cid = capture_of(str(fname), captures)
        if cid is None:
            unmatched.add(str(fname))
            continue
        out.setdefault(cid, []).append((cat, [x, y, x + w, y + h], where))
    return out, sorted(unmatched)


def read_yolo_folder(folder: Path) -> dict[str, str]:
    """The text files of a YOLO export folder (``data.yaml`` and ``labels/**/*.txt``) as ``{name: text}``."""
    folder = Path(folder)
    files = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and (p.suffix == ".txt" or p.name in ("data.yaml", "dataset.yaml", "data.yml")):
            try:
                files[str(p.relative_to(folder))] = read_regular_bytes(p).decode("utf-8")
            except UnicodeDecodeError as e:
                raise LabelImportError(f"{p}: not UTF-8 text (byte {e.start}); save it as UTF-8") from None
            except GGDataError as e:
                raise LabelImportError(str(e)) from None
    return files


def read_coco_file(path: Path) -> str:
    """The text of a COCO file to import: a regular file (a folder, FIFO or device is refused by
    name, never waited on) of at most ``config_io.MAX_JSON_BYTES``, in UTF-8."""
    from goalgrasp_data.config_io import MAX_JSON_BYTES

    path = Path(path)
    if path.is_dir():
        raise LabelImportError(f"{path}: is a folder; a COCO import is one .json file (a YOLO export is a folder: "
                               "--format yolo)")
    try:
        return read_regular_bytes(path, MAX_JSON_BYTES).decode("utf-8")
    except UnicodeDecodeError as e:
        raise LabelImportError(f"{path}: not UTF-8 text (byte {e.start}); save it as UTF-8") from None
    except GGDataError as e:
        raise LabelImportError(str(e)) from None


def _clip(boxes: list[tuple], W: int, H: int) -> list[tuple]:
    """Imported boxes ``(category, [u0, v0, u1, v1], where)`` clipped to the ``W x H`` image (pixels)."""
    return [(c, np.clip(np.asarray(b, float), 0, [W, H, W, H]).tolist(), *rest) for c, b, *rest in boxes]


def _box_problems(boxes: list[tuple], W: int, H: int) -> list[str]:
    """Problems of imported boxes by the label validator, each naming the file and line (or
    annotation) the box came from."""
    probe = {"schema_version": "1.1.0", "image": "rgb.png",
             "objects": [{"id": i + 1, "category": c, "front": b} for i, (c, b, *_) in enumerate(boxes)]}
    out = []
    for p in check_labels_doc(probe, None, W, H):
        field, _, why = p.partition(": ")
        parts = field.split("/")
        k = int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None
        src = boxes[k][2] if k is not None and len(boxes[k]) > 2 else field
        out.append(f"{src}: {why}")
    return out


def apply_import(store, boxes: dict, unmatched: list[str], max_objects: int | None = None,
                 classes: list[str] | None = None) -> dict:
    """Merge parsed boxes ``{capture: [(category, box px, where)]}`` into the store's label files,
    all or nothing (module docstring): boxes clipped to the image, then each box and each
    resulting document checked (``classes``: the categories allowed, None: any), then every
    changed file saved together (``LabelStore.write_many``, revision-checked). ``LabelImportError``
    naming the box's file and line, or ``LabelTooLarge`` for an image over ``max_objects``, before
    anything is written. Returns counts, the files that matched no capture and the captures
    ``refused`` ({capture: why}: a linked folder, an unreadable camera.json), whose boxes are
    left out."""
    refused: dict[str, str] = {}
    sizes = image_sizes(store, refused)
    merged, problems = {}, []
    for cid, bs in sorted(boxes.items()):
        if cid not in sizes:
            refused.setdefault(cid, f"{cid}: not a capture that can be labelled")
            continue
        W, H = sizes[cid]
        bs = _clip(bs, W, H)
        bad = _box_problems(bs, W, H)
        if bad:
            problems += bad
            continue
        doc = store.read(cid)
        new, a, s = merge_boxes(doc, bs)
        if max_objects is not None and len(new["objects"]) > max_objects:
            raise LabelTooLarge(f"{cid}: the import would give it {len(new['objects'])} objects, over the limit of "
                                f"{max_objects} per image; nothing was imported")
        problems += [f"{cid}/labels.json after the import: {p}" for p in check_doc(new, classes, W, H)]
        merged[cid] = (doc, new, a, s)
    if problems:
        raise LabelImportError("; ".join(problems[:5]) + (f" (and {len(problems) - 5} more)" if len(problems) > 5 else "")
                               + "; nothing was imported: fix these and import again")
    store.write_many({cid: (new, doc.get("revision", 0)) for cid, (doc, new, a, _) in merged.items() if a})
    return {"added": sum(m[2] for m in merged.values()), "skipped": sum(m[3] for m in merged.values()),
            "images": len(merged), "unmatched": unmatched, "refused": dict(sorted(refused.items()))}
