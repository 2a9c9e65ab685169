"""Label documents (``labels.json`` of a capture, schema ``labels/rcv_labels.v1``): checks,
status and progress. Pure functions on dicts; pixels are (u, v) = (column, row).

An image is **done** when the user says so: its ``reviewed`` flag (key ``r``, the "done" box).
Drawn boxes alone never make an image done, so an image with one of its four objects labelled
stays ``in progress``, ``u`` stops on it, and the exports leave it out (``export_docs``).
"""

from __future__ import annotations

from goalgrasp_data.rcv.label_doc import MAX_OBJECTS, check_labels_doc
from goalgrasp_data.rcv.labels import LABEL_SCHEMA_VERSION, LEVELS

STATUSES = ("empty", "in progress", "done")


def empty_doc(image: str = "rgb.png") -> dict:
    """A capture with no labels yet (revision 0: never saved)."""
    return {"schema_version": LABEL_SCHEMA_VERSION, "image": image, "reviewed": False, "revision": 0, "objects": []}


def check_doc(doc, classes: list[str], width: int, height: int, max_objects: int = MAX_OBJECTS) -> list[str]:
    """Problems of a label document, each naming its field: the one validator of saves, imports
    and readers (``rcv.label_doc.check_labels_doc``: every number finite and bounded, known
    classes, ids unique and in range, a front box of positive area inside the ``width x height``
    image, views of a physical scale, top and side boxes of positive area on their canvas, at
    most ``max_objects`` objects and ``LEVELS`` levels)."""
    return check_labels_doc(doc, classes, width, height, max_objects)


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


def select_docs(docs: dict[str, dict], include: str = "done") -> tuple[dict[str, dict], dict[str, str], dict[str, list[str]]]:
    """The documents an export or a label set takes (``rcv.labels.label_selection``, the one
    definition of a labelled image: done, or with ``all`` also not done with boxes), the images
    it skips ``{id: why}``, and the notes of the images taken ``{id: [object lacking levels...]}``."""
    from goalgrasp_data.rcv.labels import label_selection

    if include not in ("done", "all"):
        raise ValueError(f"include must be 'done' or 'all', got {include!r}")
    taken, skipped, notes = {}, {}, {}
    for cid, d in sorted(docs.items()):
        ok, why = label_selection(d, include)
        if ok:
            taken[cid] = d
            if why:
                notes[cid] = why
        else:
            skipped[cid] = why[0]
    return taken, skipped, notes


def export_docs(docs: dict[str, dict], include: str = "done") -> dict[str, dict]:
    """The documents an export takes (YOLO and COCO take the same ones, ``select_docs``)."""
    return select_docs(docs, include)[0]


def next_id(doc: dict) -> int:
    return max([o["id"] for o in doc.get("objects", [])], default=0) + 1
