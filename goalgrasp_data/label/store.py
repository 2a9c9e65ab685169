"""The label store: capture folders under one root and their ``labels.json``, the only files the
labelling tool writes (plus exports under ``ROOT/exports/``).

Rules (docs/labelling.md):
* A capture id is the name of a direct sub-folder of the root that holds ``camera.json``; any
  other name (``..``, a slash, a hidden or missing folder) is refused, so nothing outside the
  root is read or written.
* Every file is resolved before it is read or written: a file in a capture (``rgb.png``,
  ``depth.png``, ``camera.json``, ``labels.json``...) that is a symbolic link leading outside the
  root refuses the whole capture (``Outside``, HTTP 403). A capture folder that is itself a link
  (to a folder inside the root or not) is never followed: it is refused by name the same way,
  listed with its message, and skipped by imports and exports; the other captures go on.
* Only regular files are read: a ``labels.json`` that is a FIFO, socket or device is refused by
  name without being opened for reading (``rcv.label_doc.read_regular_bytes``), so no request
  ever waits on one.
* Writes are atomic: a temporary file in the capture folder, flushed and fsynced, then
  ``os.replace``; a crash leaves the old file or the new one, never half of one.
* ``write_many`` saves several captures all or nothing: every revision is checked and every
  new file written beside its old one before the first is renamed into place; a failure before
  that point leaves every file as it was, one after it puts the renamed ones back.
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
from goalgrasp_data.label.document import empty_doc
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
        if (self.root / cid).is_symlink():
            raise Outside(f"{cid} is a link to another folder; the tool labels only capture folders that are in "
                          f"{self.root.name}/ themselves, never through a link: move or copy the capture in")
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
        if not (p.exists() or p.is_symlink()):
            return empty_doc(find_rgb(f).name)
        try:                        # schema and numbers only: a file that fails the validator stays fixable
            doc = read_labels_json(p, check=False)
        except CaptureError as e:
            raise CaptureError(self.rel(p), e.problem) from None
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
        return self.write_many({cid: (doc, base_revision)})[cid]

    def write_many(self, saves: dict[str, tuple[dict, int]]) -> dict[str, dict]:
        """Save ``{cid: (doc, base_revision)}`` all or nothing (module docstring); returns the
        saved documents. ``Conflict`` if any file moved on past its base (nothing written); a
        document that cannot be JSON (NaN) is refused before anything is written. The caller has
        checked the documents."""
        folders = {cid: self.folder(cid) for cid in sorted(saves)}
        tag = f"{os.getpid()}-{threading.get_ident()}"
        with contextlib.ExitStack() as stack:
            for cid, f in folders.items():                # sorted: two writers never wait on each other
                stack.enter_context(self._lock(cid, f))
            texts, out = {}, {}
            for cid, (doc, base) in saves.items():
                current = self.read(cid)
                if int(current.get("revision", 0)) != int(base):
                    raise Conflict(cid, base, current)
                out[cid] = dict(doc, schema_version=LABEL_SCHEMA_VERSION, revision=int(base) + 1)
                try:
                    texts[cid] = json.dumps(out[cid], indent=1, allow_nan=False)
                except ValueError as e:                   # the last guard: never write NaN / Infinity
                    raise CaptureError(f"{cid}/{LABELS}", f"not saved: {e}") from None
            tmps = {cid: folders[cid] / f".{LABELS}.partial-{tag}" for cid in saves}
            old: dict[str, bytes | None] = {}
            try:
                for cid, text in texts.items():
                    with open(tmps[cid], "w") as fh:
                        fh.write(text)
                        fh.flush()
                        os.fsync(fh.fileno())
                for cid in saves:
                    dst = folders[cid] / LABELS
                    old[cid] = dst.read_bytes() if dst.is_file() else None
                    os.replace(tmps[cid], dst)
            except BaseException:
                self._put_back(folders, old, tmps)
                raise
            finally:
                for t in tmps.values():
                    t.unlink(missing_ok=True)
            return out

    def _put_back(self, folders: dict[str, Path], old: dict[str, bytes | None], tmps: dict[str, Path]) -> None:
        """Undo the renames of a ``write_many`` that failed half way: each replaced file gets its
        old bytes back (atomically, beside it), a file that did not exist is removed."""
        for cid, data in old.items():
            dst = folders[cid] / LABELS
            if not tmps[cid].exists():                    # renamed into place: put the old one back
                if data is None:
                    dst.unlink(missing_ok=True)
                else:
                    back = tmps[cid].with_suffix(".back")
                    back.write_bytes(data)
                    os.replace(back, dst)

    def read_all(self) -> tuple[dict[str, dict], dict[str, str]]:
        """Every capture's document, and the problems of those that cannot be read ({id: message})."""
        docs, bad = {}, {}
        for cid in self.captures():
            try:
                docs[cid] = self.read(cid)
            except GGDataError as e:
                bad[cid] = str(e)
        return docs, bad
