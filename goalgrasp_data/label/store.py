"""The label store: capture folders under one root and their ``labels.json``, the only files the
labelling tool writes (plus exports under ``ROOT/exports/``).

Rules (docs/labelling.md):
* A capture id is the name of a direct sub-folder of the root that holds ``camera.json``; any
  other name (``..``, a slash, a hidden or missing folder) is refused, so nothing outside the
  root is read or written.
* Every file is resolved before it is read or written: a capture folder, or any file in it
  (``rgb.png``, ``depth.png``, ``camera.json``, ``labels.json``...), that is a symbolic link
  leading outside the root refuses the whole capture (``Outside``, HTTP 403).
* Writes are atomic: a temporary file in the capture folder, flushed and fsynced, then
  ``os.replace``; a crash leaves the old file or the new one, never half of one.
* Every save names the revision it was based on; the store refuses a save whose base is not the
  file's current revision (``Conflict``). Two tabs on one image therefore cannot overwrite each
  other: the second one to save is told, and reloads. The check and the write happen under a
  lock (a thread lock and ``fcntl.flock`` on ``.labels.lock``), so two servers on one folder
  follow the same rule.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import threading
from pathlib import Path

from goalgrasp_data.errors import CaptureError, GGDataError
from goalgrasp_data.label.document import empty_doc, first_non_finite
from goalgrasp_data.rcv.labels import LABEL_SCHEMA_VERSION, read_labels_json

LABELS = "labels.json"
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class NotFound(GGDataError, LookupError):
    """No such capture in the root."""


class Forbidden(GGDataError, PermissionError):
    """A capture id that would reach outside the root."""


class Outside(Forbidden):
    """A capture whose folder or one of its files is a link that leaves the captures folder."""


class Conflict(GGDataError):
    """A save based on an older revision than the file's (another tab or process saved first)."""

    def __init__(self, cid: str, base: int, current: dict):
        self.current = current
        super().__init__(f"{cid}/{LABELS}: this save is based on revision {base} but the file is at revision "
                         f"{current.get('revision', 0)} (saved from another tab or window); reload to see those labels")


class LabelStore:
    """Capture folders under ``root`` and their label files (see the module docstring)."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()
        if not self.root.is_dir():
            raise CaptureError(self.root, "captures folder does not exist")
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    def captures(self) -> list[str]:
        """Capture ids, sorted: sub-folders holding ``camera.json`` (hidden ones skipped)."""
        return sorted(p.name for p in self.root.iterdir()
                      if p.is_dir() and not p.name.startswith(".") and (p / "camera.json").is_file())

    def folder(self, cid: str) -> Path:
        """The folder of capture ``cid``; ``Forbidden`` for a name that leaves the root,
        ``NotFound`` for one that is not a capture."""
        if not isinstance(cid, str) or not _ID.match(cid) or ".." in cid:
            raise Forbidden(f"{cid!r} is not a capture name (letters, digits, '.', '_', '-'; no path)")
        p = (self.root / cid).resolve()
        if p.parent != self.root:
            raise Forbidden(f"{cid!r} leads outside the captures folder")
        if not (p / "camera.json").is_file():
            raise NotFound(f"{cid!r}: no such capture in {self.root.name}/ (a capture folder holds camera.json)")
        for f in p.iterdir():                        # a link inside the capture must stay inside the root
            if f.is_symlink() and not self.inside(f):
                raise Outside(f"{cid}/{f.name} is a link to a file outside {self.root.name}/; the tool reads and "
                              f"writes only inside the captures folder: copy the file in instead of linking it")
        return p

    def inside(self, path: Path) -> bool:
        """Whether ``path``, with every link resolved, is inside the root."""
        try:
            return Path(path).resolve().is_relative_to(self.root)
        except (OSError, RuntimeError):               # a link loop
            return False

    def file(self, cid: str, name: str) -> Path:
        """A file of capture ``cid`` (``folder`` checks), resolved; ``Outside`` if it is not in the root."""
        if "/" in name or "\\" in name or name.startswith("."):
            raise Forbidden(f"{name!r} is not a file name of a capture")
        p = self.folder(cid) / name
        if not self.inside(p):
            raise Outside(f"{cid}/{name} leads outside {self.root.name}/")
        return p.resolve()

    def rel(self, path: Path) -> str:
        """A path as the user sees it: relative to the root's parent."""
        try:
            return str(Path(path).resolve().relative_to(self.root.parent))
        except ValueError:
            return Path(path).name

    def read(self, cid: str) -> dict:
        """The label document of ``cid`` (an empty one, revision 0, if never saved). A corrupt file
        raises ``CaptureError`` and is left as it is."""
        from goalgrasp_data.scene.capture_io import find_rgb

        f = self.folder(cid)
        p = f / LABELS
        if not p.exists():
            return empty_doc(find_rgb(f).name)
        try:
            doc = read_labels_json(p)
        except CaptureError as e:
            raise CaptureError(self.rel(p), e.problem) from None
        bad = first_non_finite(doc)
        if bad:
            raise CaptureError(self.rel(p), f"{bad[0]} is {bad[1]}, which is not JSON (no NaN or Infinity); fix "
                                            f"that number, or move the file away to label the image again, then reload")
        doc.setdefault("revision", 0)
        doc.setdefault("reviewed", False)
        return doc

    @contextlib.contextmanager
    def _lock(self, cid: str, folder: Path):
        with self._guard:
            lk = self._locks.setdefault(cid, threading.Lock())
        with lk, open(folder / ".labels.lock", "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def write(self, cid: str, doc: dict, base_revision: int) -> dict:
        """Save ``doc`` if the file is still at ``base_revision``; returns the saved document
        (revision + 1). ``Conflict`` (nothing written) otherwise. The caller has checked ``doc``."""
        f = self.folder(cid)
        with self._lock(cid, f):
            current = self.read(cid)
            if int(current.get("revision", 0)) != int(base_revision):
                raise Conflict(cid, base_revision, current)
            out = dict(doc)
            out["schema_version"] = LABEL_SCHEMA_VERSION
            out["revision"] = int(base_revision) + 1
            tmp = f / f".{LABELS}.partial-{os.getpid()}-{threading.get_ident()}"
            try:
                try:
                    text = json.dumps(out, indent=1, allow_nan=False)
                except ValueError as e:                 # the last guard: never write NaN / Infinity
                    raise CaptureError(f"{cid}/{LABELS}", f"not saved: {e}") from None
                with open(tmp, "w") as fh:
                    fh.write(text)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, f / LABELS)
            finally:
                tmp.unlink(missing_ok=True)
            return out

    def read_all(self) -> tuple[dict[str, dict], dict[str, str]]:
        """Every capture's document, and the problems of those that cannot be read ({id: message})."""
        docs, bad = {}, {}
        for cid in self.captures():
            try:
                docs[cid] = self.read(cid)
            except GGDataError as e:
                bad[cid] = str(e)
        return docs, bad
