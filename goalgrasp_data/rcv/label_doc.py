"""The one validator of a label document (a capture's ``labels.json``, schema
``labels/rcv_labels.v1``), and the reader that opens only regular files.

Every path into or out of a label document goes through ``check_labels_doc``: a save of the
labelling tool, a YOLO or COCO import (before anything is written), and the readers
(``gg-data rcv labels``, ``gg-data label-export``, a ``labels.json`` box source), which refuse a
hand-edited file that fails it by name and go on with the other captures.

What a document must be, beyond the schema (pixels (u, v) = (column, row); metres in the table
frame, z up):

* every number finite and representable (JSON has no NaN / Infinity; an integer beyond
  ``MAX_JSON_INT`` is refused before anything converts it to a float);
* ids in ``[1, MAX_ID]``, unique; at most ``max_objects`` objects and ``LEVELS`` levels each;
* a front box with positive area (at least ``MIN_BOX_PX`` on each side) inside the image
  (``FRONT_SLACK_PX`` of slack);
* per level a view of ``MIN_SCALE_M`` .. ``MAX_SCALE_M`` metres per pixel, ``size_px`` up to
  ``MAX_SIZE_PX``, centred within ``MAX_CENTER_M`` of the table origin; top and side boxes of at
  least ``MIN_BOX_PX`` on each side that overlap the canvas and reach at most one canvas beyond it;
* a ``prev_box_table`` / ``box_table`` that is a box: centre within ``MAX_CENTER_M``, sides in
  ``[MIN_BOX_M, MAX_BOX_M]``, a rotation matrix.

Each problem names its field as a path (``objects/2/levels/0/view/scale_m``). Pure functions on
dicts, vectorised over objects and levels with numpy, except ``read_regular_text``.
"""

from __future__ import annotations

import math
import os
import stat
from pathlib import Path

import numpy as np

#: largest integer a JSON number may hold here: JavaScript's exact integer limit (2**53 - 1,
#: Number.MAX_SAFE_INTEGER), so the browser reads back what the server wrote
MAX_JSON_INT = 2 ** 53 - 1
#: object ids are int32 (the range COCO tools and ``rcv labels``' file names handle)
MAX_ID = 2 ** 31 - 1
#: most objects a document read from disk may hold (the largest ``gg-data label --max-objects``)
MAX_OBJECTS = 10 ** 6
#: recursion levels of RCV (``rcv.labels.LEVELS``; repeated here so this module stands alone)
LEVELS = 2
#: a view's metres per pixel: the tool renders 0.002 (``rcv.labels.VIEW_SCALE_M``); 0.1 mm to
#: 5 cm per pixel covers a 2.6 cm to 12.8 m canvas of 256 px, anything beyond is no tabletop view
MIN_SCALE_M = 1e-4
MAX_SCALE_M = 0.05
MIN_SIZE_PX = 16
MAX_SIZE_PX = 4096
MAX_CENTER_M = 100.0
MAX_ANGLE_RAD = 100.0
#: smallest side of a drawn box (front, top, side), pixels
MIN_BOX_PX = 1.0
#: a front box may start this far left of / above the image (its corners are pixel centres)
FRONT_SLACK_PX = 1.0
#: sides of a stored 3D box, metres: at least the smallest view's pixel, at most a room
MIN_BOX_M = 1e-4
MAX_BOX_M = 10.0
#: largest JSON file read (bytes): a label document of ``MAX_OBJECTS`` objects fits
MAX_LABELS_BYTES = 256 << 20


def _describe(v) -> str:
    if isinstance(v, int):                    # never str() a huge int (Python refuses > 4300 digits)
        return f"an integer of {max(1, int(v.bit_length() * 0.30103) + 1)} digits"
    return repr(v)


def first_bad_number(x, where: str = "") -> tuple[str, str] | None:
    """The path (``a/0/b``) and a description of the first number of a JSON-like value that is
    NaN, infinite, or an integer beyond ``MAX_JSON_INT``; None if there is none. Iterative, so a
    deeply nested hostile document cannot exhaust the stack."""
    stack = [(where, x)]
    while stack:
        path, v = stack.pop()
        if isinstance(v, bool):
            continue
        if isinstance(v, float):
            if not math.isfinite(v):
                return path or "(the body)", f"{v} is not a finite number (JSON has no NaN or Infinity)"
        elif isinstance(v, int):
            if abs(v) > MAX_JSON_INT:
                return path or "(the body)", f"{_describe(v)} is too large (at most {MAX_JSON_INT})"
        elif isinstance(v, dict):
            stack.extend((f"{path}/{k}" if path else str(k), w) for k, w in reversed(list(v.items())))
        elif isinstance(v, list):
            stack.extend((f"{path}/{i}" if path else str(i), w) for i, w in reversed(list(enumerate(v))))
    return None


def _rows(mask: np.ndarray, limit: int = 5) -> list[int]:
    return [int(i) for i in np.flatnonzero(mask)[:limit]]


def _short(a) -> str:
    return "[" + ", ".join(f"{float(x):.6g}" for x in np.ravel(a)) + "]"


def check_box3d(d: dict, where: str) -> list[str]:
    """Problems of a stored 3D box ``{center, size, R}`` (table frame, metres; schema-checked)."""
    c, s, R = (np.asarray(d[k], float) for k in ("center", "size", "R"))
    out = []
    if np.abs(c).max() > MAX_CENTER_M:
        out.append(f"{where}/center: {_short(c)} is more than {MAX_CENTER_M} m from the table origin")
    if not ((s >= MIN_BOX_M).all() and (s <= MAX_BOX_M).all()):
        out.append(f"{where}/size: {_short(s)} m is out of range [{MIN_BOX_M}, {MAX_BOX_M}] m per side")
    if np.abs(R).max() > 1 + 1e-4 or not (np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0):
        out.append(f"{where}/R: not a rotation matrix (orthonormal, det +1)")
    return out


def _check_fronts(objs: list[dict], width, height) -> list[str]:
    """Front boxes ``(n, 4)`` [u0, v0, u1, v1], vectorised over objects."""
    F = np.asarray([o["front"] for o in objs], float).reshape(-1, 4)
    out = []
    flat = (F[:, 2] - F[:, 0] < MIN_BOX_PX) | (F[:, 3] - F[:, 1] < MIN_BOX_PX)
    out += [f"objects/{i}/front: {_short(F[i])} has no area (need u0 + {MIN_BOX_PX:g} <= u1 and "
            f"v0 + {MIN_BOX_PX:g} <= v1, pixels)" for i in _rows(flat)]
    if width is not None and height is not None:
        off = ((F[:, :2] < -FRONT_SLACK_PX).any(1) | (F[:, 2] > width) | (F[:, 3] > height))
        out += [f"objects/{i}/front: {_short(F[i])} leaves the {width}x{height} image" for i in _rows(off)]
    return out


def _check_levels(objs: list[dict]) -> list[str]:
    """View records and top / side boxes of every level of every object, vectorised over levels."""
    out = []
    too_many = [i for i, o in enumerate(objs) if len(o.get("levels", [])) > LEVELS]
    out += [f"objects/{i}/levels: {len(objs[i]['levels'])} levels, RCV uses {LEVELS}" for i in too_many[:5]]
    where = [f"objects/{i}/levels/{k}" for i, o in enumerate(objs) for k in range(len(o.get("levels", [])))]
    levs = [lev for o in objs for lev in o.get("levels", [])]
    if not levs:
        return out
    scale = np.array([lv["view"]["scale_m"] for lv in levs], float)
    size = np.array([lv["view"]["size_px"] for lv in levs], float)
    center = np.array([lv["view"]["center_table"] for lv in levs], float)
    top = np.array([lv["top"] for lv in levs], float)
    side = np.array([lv["side"] for lv in levs], float)
    bad = ~((scale >= MIN_SCALE_M) & (scale <= MAX_SCALE_M))
    out += [f"{where[j]}/view/scale_m: {scale[j]:.6g} m per pixel is out of range [{MIN_SCALE_M}, {MAX_SCALE_M}]"
            for j in _rows(bad)]
    bad = size > MAX_SIZE_PX
    out += [f"{where[j]}/view/size_px: {int(size[j])} is out of range [{MIN_SIZE_PX}, {MAX_SIZE_PX}]" for j in _rows(bad)]
    bad = np.abs(center).max(1) > MAX_CENTER_M
    out += [f"{where[j]}/view/center_table: {_short(center[j])} is more than {MAX_CENTER_M} m from the table origin"
            for j in _rows(bad)]
    n = np.minimum(size, MAX_SIZE_PX)[:, None]
    bad = (top[:, 2] < MIN_BOX_PX) | (top[:, 3] < MIN_BOX_PX)
    out += [f"{where[j]}/top: {_short(top[j])} has no area (width and height at least {MIN_BOX_PX:g} px)"
            for j in _rows(bad)]
    half = 0.5 * np.maximum(top[:, 2], top[:, 3])[:, None]
    bad = (np.abs(top[:, :2] - n / 2) > n / 2 + half).any(1) | (top[:, 2:4] > 2 * n).any(1)
    out += [f"{where[j]}/top: {_short(top[j])} leaves the {int(size[j])} px view" for j in _rows(bad)]
    bad = np.abs(top[:, 4]) > MAX_ANGLE_RAD
    out += [f"{where[j]}/top/4: angle {top[j, 4]:.6g} rad is out of range (|angle| <= {MAX_ANGLE_RAD})"
            for j in _rows(bad)]
    bad = (side[:, 2] - side[:, 0] < MIN_BOX_PX) | (side[:, 3] - side[:, 1] < MIN_BOX_PX)
    out += [f"{where[j]}/side: {_short(side[j])} has no area (need u0 + {MIN_BOX_PX:g} <= u1 and "
            f"v0 + {MIN_BOX_PX:g} <= v1, pixels)" for j in _rows(bad)]
    bad = ((side[:, 2:] <= 0).any(1) | (side[:, :2] >= n).any(1) | (side < -n).any(1) | (side > 2 * n).any(1))
    out += [f"{where[j]}/side: {_short(side[j])} leaves the {int(size[j])} px view" for j in _rows(bad)]
    for j, lv in enumerate(levs):
        if "prev_box_table" in lv["view"]:
            out += check_box3d(lv["view"]["prev_box_table"], f"{where[j]}/view/prev_box_table")
    return out


def check_labels_doc(doc, classes=None, width: int | None = None, height: int | None = None,
                     max_objects: int = MAX_OBJECTS) -> list[str]:
    """Problems of a label document, each naming its field (module docstring); empty when it is
    valid. ``classes``: the category names allowed (None: any); ``width`` x ``height``: the
    image in pixels (None: the in-image check is skipped). Checks in order, each stopping at
    its own problems: numbers, schema, counts, then every field."""
    from goalgrasp_data.schemas import validate_json

    if not isinstance(doc, dict):
        return [f"(the document): must be a JSON object, got {type(doc).__name__}"]
    bad = first_bad_number(doc)
    if bad:
        return [f"{bad[0]}: {bad[1]}"]
    problems = validate_json(doc, "labels/rcv_labels.v1")
    if problems:
        return problems
    objs = doc["objects"]
    if len(objs) > max_objects:
        return [f"objects: {len(objs)} objects, more than {max_objects} per image"]
    if doc.get("revision", 0) > MAX_JSON_INT:
        problems.append(f"revision: more than {MAX_JSON_INT}")
    ids = np.array([o["id"] for o in objs], np.int64)
    problems += [f"objects/{i}/id: {int(ids[i])} is out of range [1, {MAX_ID}]" for i in _rows(ids > MAX_ID)]
    _, first = np.unique(ids, return_index=True)
    twice = np.ones(len(ids), bool)
    twice[first] = False
    problems += [f"objects/{i}/id: {int(ids[i])} is used twice" for i in _rows(twice)]
    if classes is not None:
        known = set(classes)
        problems += [f"objects/{i}/category: {o['category'][:80]!r} is not one of {list(classes)}"
                     for i, o in enumerate(objs) if o["category"] not in known][:5]
    problems += _check_fronts(objs, width, height)
    problems += _check_levels(objs)
    for i, o in enumerate(objs):
        if "box_table" in o:
            problems += check_box3d(o["box_table"], f"objects/{i}/box_table")
    return problems


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device")):
        if test(mode):
            return name
    return "not a regular file"


def read_regular_bytes(path: str | Path, limit: int = MAX_LABELS_BYTES) -> bytes:
    """The bytes of ``path`` if it is a regular file (after links) of at most ``limit`` bytes.
    A FIFO, socket, device or folder is refused by name without waiting on it: the file is
    opened non-blocking and checked with ``fstat`` before a byte is read. ``CaptureError``
    naming the file otherwise."""
    from goalgrasp_data.errors import CaptureError

    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise CaptureError(path, "file not found") from None
    except OSError as e:
        raise CaptureError(path, f"cannot be opened ({e.strerror or e})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CaptureError(path, f"is {_kind(st.st_mode)}, not a regular file; only regular files are read: "
                                     "remove it (or replace it with the file itself)")
        if st.st_size > limit:
            raise CaptureError(path, f"{st.st_size} bytes, more than such a file may be ({limit})")
        os.set_blocking(fd, True)
        chunks, n = [], 0
        while n <= limit:
            b = os.read(fd, min(1 << 20, limit + 1 - n))
            if not b:
                break
            chunks.append(b)
            n += len(b)
    except OSError as e:
        raise CaptureError(path, f"cannot be read ({e.strerror or e})") from None
    finally:
        os.close(fd)
    if n > limit:
        raise CaptureError(path, f"more than such a file may be ({limit} bytes)")
    return b"".join(chunks)


def regular_or_absent(path: str | Path) -> str | None:
    """None if ``path`` is absent or a regular file (after links); else why it cannot be read
    (``is a FIFO (named pipe), not a regular file``), without opening it."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None if not os.path.lexists(path) else "is a link to nothing"
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"
    return None if stat.S_ISREG(st.st_mode) else f"is {_kind(st.st_mode)}, not a regular file"
