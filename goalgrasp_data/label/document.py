"""Label documents (``labels.json`` of a capture, schema ``labels/rcv_labels.v1``): checks,
status and progress. Pure functions on dicts; pixels are (u, v) = (column, row).

An image is **done** when the user says so: its ``reviewed`` flag (key ``r``, the "done" box).
Drawn boxes alone never make an image done, so an image with one of its four objects labelled
stays ``in progress``, ``u`` stops on it, and the exports leave it out (``export_docs``).
"""

from __future__ import annotations

import math

from goalgrasp_data.rcv.labels import LABEL_SCHEMA_VERSION, LEVELS
from goalgrasp_data.schemas import validate_json

STATUSES = ("empty", "in progress", "done")
#: plausible ranges of the numbers in a level record (the tool's views are VIEW_SCALE_M = 2 mm per
#: pixel on VIEW_SIZE_PX = 256 canvases): anything outside is a corrupt or hostile document
MAX_SCALE_M = 0.05
MAX_SIZE_PX = 4096
MAX_CENTER_M = 100.0
MAX_ANGLE_RAD = 100.0


def empty_doc(image: str = "rgb.png") -> dict:
    """A capture with no labels yet (revision 0: never saved)."""
    return {"schema_version": LABEL_SCHEMA_VERSION, "image": image, "reviewed": False, "revision": 0, "objects": []}


def first_non_finite(x, where: str = "") -> tuple[str, float] | None:
    """The path (``a/0/b``) and value of the first NaN or infinite number in a JSON-like value,
    or None. Iterative, so a deeply nested hostile document cannot exhaust the stack."""
    stack = [(where, x)]
    while stack:
        path, v = stack.pop()
        if isinstance(v, float):
            if not math.isfinite(v):
                return path or "(the body)", v
        elif isinstance(v, dict):
            stack.extend((f"{path}/{k}" if path else str(k), w) for k, w in reversed(list(v.items())))
        elif isinstance(v, list):
            stack.extend((f"{path}/{i}" if path else str(i), w) for i, w in reversed(list(enumerate(v))))
    return None


def check_doc(doc, classes: list[str], width: int, height: int) -> list[str]:
    """Problems of a label document, each naming its field: the schema, then what the schema
    cannot say (every number finite, known class, ids unique, a front box inside the ``width x
    height`` image with positive size, top and side boxes of positive size inside plausible ranges
    (``MAX_*``), no more than ``LEVELS`` levels)."""
    bad = first_non_finite(doc)
    if bad:
        return [f"{bad[0]}: {bad[1]} is not a finite number (JSON has no NaN or Infinity)"]
    problems = validate_json(doc, "labels/rcv_labels.v1")
    if problems:
        return problems
    seen = set()
    for i, o in enumerate(doc["objects"]):
        where = f"objects/{i}"
        if o["id"] in seen:
            problems.append(f"{where}/id: {o['id']} is used twice")
        seen.add(o["id"])
        if o["category"] not in classes:
            problems.append(f"{where}/category: {o['category']!r} is not one of {classes}")
        u0, v0, u1, v1 = o["front"]
        if not (u1 - u0 >= 1 and v1 - v0 >= 1):
            problems.append(f"{where}/front: {o['front']} has no area (need u0 < u1, v0 < v1)")
        if u0 < -1 or v0 < -1 or u1 > width or v1 > height:
            problems.append(f"{where}/front: {o['front']} leaves the {width}x{height} image")
        levels = o.get("levels", [])
        if len(levels) > LEVELS:
            problems.append(f"{where}/levels: {len(levels)} levels, RCV uses {LEVELS}")
        for k, lev in enumerate(levels):
            lw = f"{where}/levels/{k}"
            view = lev["view"]
            if not view["scale_m"] <= MAX_SCALE_M:
                problems.append(f"{lw}/view/scale_m: {view['scale_m']} m per pixel is out of range (0, {MAX_SCALE_M}]")
            if view["size_px"] > MAX_SIZE_PX:
                problems.append(f"{lw}/view/size_px: {view['size_px']} is out of range [16, {MAX_SIZE_PX}]")
            if max(abs(c) for c in view["center_table"]) > MAX_CENTER_M:
                problems.append(f"{lw}/view/center_table: {view['center_table']} is more than {MAX_CENTER_M} m away")
            lim = 10 * min(view["size_px"], MAX_SIZE_PX)
            top, s = lev["top"], lev["side"]
            if top[2] <= 0 or top[3] <= 0:
                problems.append(f"{lw}/top: {top} has no area")
            if max(abs(c) for c in top[:4]) > lim:
                problems.append(f"{lw}/top: {top} leaves the {view['size_px']} px view by far")
            if abs(top[4]) > MAX_ANGLE_RAD:
                problems.append(f"{lw}/top/4: angle {top[4]} rad is out of range (|angle| <= {MAX_ANGLE_RAD})")
            if not (s[2] > s[0] and s[3] > s[1]):
                problems.append(f"{lw}/side: {s} has no area")
            if max(abs(c) for c in s) > lim:
                problems.append(f"{lw}/side: {s} leaves the {view['size_px']} px view by far")
    return problems


def object_complete(o: dict) -> bool:
    """An object is complete when every recursion level has its top and side boxes."""
    return len(o.get("levels", [])) >= LEVELS


def is_done(doc: dict) -> bool:
    """Whether the user marked the image done (its ``reviewed`` flag)."""
    return bool(doc.get("reviewed"))


def doc_status(doc: dict) -> str:
    """``done`` (the user marked it so), else ``empty`` (no objects) or ``in progress``."""
    if is_done(doc):
        return "done"
    return "in progress" if doc.get("objects") else "empty"


def incomplete(doc: dict) -> int:
    """How many objects of ``doc`` still lack a recursion level."""
    return sum(not object_complete(o) for o in doc.get("objects", []))


def progress(docs: dict[str, dict]) -> dict:
    """Progress over captures ``{id: doc}``: images done / total, per status, objects still
    lacking a level, and objects per class (complete or not)."""
    per_status = {s: 0 for s in STATUSES}
    per_class: dict[str, int] = {}
    for d in docs.values():
        per_status[doc_status(d)] += 1
        for o in d.get("objects", []):
            per_class[o["category"]] = per_class.get(o["category"], 0) + 1
    return {"total": len(docs), "done": per_status["done"], "status": per_status,
            "incomplete_objects": sum(incomplete(d) for d in docs.values()),
            "per_class": dict(sorted(per_class.items()))}


def export_docs(docs: dict[str, dict], include: str = "done") -> dict[str, dict]:
    """The documents an export takes (YOLO and COCO take the same ones): ``done`` the images
    the user marked done (an empty done image is a true negative); ``all`` also the images with
    boxes that are not done yet (never an image with no boxes that is not done)."""
    if include not in ("done", "all"):
        raise ValueError(f"include must be 'done' or 'all', got {include!r}")
    return {cid: d for cid, d in sorted(docs.items())
            if is_done(d) or (include == "all" and d.get("objects"))}


def next_id(doc: dict) -> int:
    return max([o["id"] for o in doc.get("objects", [])], default=0) + 1
