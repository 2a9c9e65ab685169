"""Label documents (``labels.json`` of a capture, schema ``labels/rcv_labels.v1``): checks,
status and progress. Pure functions on dicts; pixels are (u, v) = (column, row)."""

from __future__ import annotations

from goalgrasp_data.rcv.labels import LABEL_SCHEMA_VERSION, LEVELS
from goalgrasp_data.schemas import validate_json

STATUSES = ("empty", "partial", "labelled")


def empty_doc(image: str = "rgb.png") -> dict:
    """A capture with no labels yet (revision 0: never saved)."""
    return {"schema_version": LABEL_SCHEMA_VERSION, "image": image, "reviewed": False, "revision": 0, "objects": []}


def check_doc(doc, classes: list[str], width: int, height: int) -> list[str]:
    """Problems of a label document, each naming its field: the schema, then what the schema
    cannot say (known class, ids unique, a front box inside the ``width x height`` image with
    positive size, top and side boxes of positive size, no more than ``LEVELS`` levels)."""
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
            if lev["top"][2] <= 0 or lev["top"][3] <= 0:
                problems.append(f"{where}/levels/{k}/top: {lev['top']} has no area")
            s = lev["side"]
            if not (s[2] > s[0] and s[3] > s[1]):
                problems.append(f"{where}/levels/{k}/side: {s} has no area")
    return problems


def object_complete(o: dict) -> bool:
    """An object is complete when every recursion level has its top and side boxes."""
    return len(o.get("levels", [])) >= LEVELS


def doc_status(doc: dict) -> str:
    """``empty`` (no objects), ``partial`` (an object still lacks a level) or ``labelled``."""
    objs = doc.get("objects", [])
    if not objs:
        return "empty"
    return "labelled" if all(object_complete(o) for o in objs) else "partial"


def progress(docs: dict[str, dict]) -> dict:
    """Progress over captures ``{id: doc}``: images labelled / total, reviewed, per status, and
    objects per class (complete or not)."""
    per_status = {s: 0 for s in STATUSES}
    per_class: dict[str, int] = {}
    reviewed = 0
    for d in docs.values():
        per_status[doc_status(d)] += 1
        reviewed += bool(d.get("reviewed"))
        for o in d.get("objects", []):
            per_class[o["category"]] = per_class.get(o["category"], 0) + 1
    return {"total": len(docs), "labelled": per_status["labelled"], "reviewed": reviewed,
            "status": per_status, "per_class": dict(sorted(per_class.items()))}


def next_id(doc: dict) -> int:
    return max([o["id"] for o in doc.get("objects", [])], default=0) + 1
