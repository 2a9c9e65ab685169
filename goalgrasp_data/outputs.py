"""Where a command's output goes: the one rule every ``gg-data`` command that writes follows.

A command deletes or replaces only what it wrote itself (README "Conventions"):

* ``--out`` that does not exist, or is an empty folder, is written.
* ``--out`` that exists is replaced only when it is this command's own output (a folder whose
  marker file ``.gg-data-output.json`` names the command and whose files are still the ones it
  wrote: same names, sizes and modification times), or with ``--overwrite``. A file cannot say
  who wrote it (``boxes.json`` is meant to be edited by hand), so an existing file is replaced
  only with ``--overwrite``. A symbolic link is never followed to be replaced: with
  ``--overwrite`` the link itself is replaced and its target left alone.
* Never, not even with ``--overwrite``, is a path replaced that is, holds or lies inside one of
  the command's inputs (compared as real paths, symbolic links resolved); a new ``--out`` inside
  an input that the command reads whole (``walks``: a folder of captures, a label set) is
  refused too, since the command would read its own output.
* What a command writes goes first to a hidden staging sibling (``.NAME.gg-staging-PID-XXXX``)
  that is renamed into place when complete: a folder by an atomic exchange (``renameat2``
  ``RENAME_EXCHANGE``; where a file system lacks it, the old folder is renamed aside first), a
  file by ``os.replace``. A kill leaves the old output or the new one under its name, never a
  half; staging left by a killed run is removed by the next run on the same ``--out``.
* A write that fails (full disk, read-only file system, no permission) is an ``OutputError``
  naming ``--out`` and the cause; the staging is removed and the old output kept.

Commands that resume in place (``synth``, ``build-dataset``) never replace: they take an ``own``
test (their manifest is there) and write into the folder.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Callable, Iterable

from goalgrasp_data.errors import GGDataError

#: the marker file a command's output folder carries (its command, version and file listing)
MARKER = ".gg-data-output.json"
#: the infix of staging names: ``.NAME.gg-staging-PID-XXXXXXXX[.suffix]``
STAGING = ".gg-staging-"
_MARKER_MAX_BYTES = 64 * 1024 * 1024


class OutputError(GGDataError, ValueError):
    """An ``--out`` that a command refuses to write or replace, or a write that failed."""


def _abs(p: str | Path) -> str:
    return os.path.abspath(os.fspath(p))


def _real(p: str | Path) -> str:
    return os.path.realpath(_abs(p))


def _inside(child: str, parent: str) -> bool:
    """``child`` lies strictly inside folder ``parent`` (both absolute, normalised)."""
    return child != parent and os.path.commonpath([child, parent]) == parent


def listing(folder: str | Path) -> dict[str, list[int] | None]:
    """Every entry under ``folder`` (not following links), relative path -> [size, mtime_ns] for
    files and links, None for folders; the marker file itself left out."""
    folder = os.fspath(folder)
    out: dict[str, list[int] | None] = {}
    for root, dirs, files in os.walk(folder):
        rel = os.path.relpath(root, folder)
        for d in dirs:
            p = os.path.join(root, d)
            key = os.path.normpath(os.path.join(rel, d))
            if os.path.islink(p):
                st = os.lstat(p)
                out[key] = [st.st_size, st.st_mtime_ns]
            else:
                out[key + "/"] = None
        for f in files:
            key = os.path.normpath(os.path.join(rel, f))
            if key == MARKER:
                continue
            st = os.lstat(os.path.join(root, f))
            out[key] = [st.st_size, st.st_mtime_ns]
    return out


def is_own_output(folder: str | Path, command: str) -> bool:
    """``folder`` holds the marker of ``command`` and exactly the files that command wrote
    there (names, sizes, modification times unchanged since)."""
    m = Path(folder) / MARKER
    try:
        if m.is_symlink() or not m.is_file() or m.stat().st_size > _MARKER_MAX_BYTES:
            return False
        rec = json.loads(m.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(rec, dict) or rec.get("command") != command or not isinstance(rec.get("files"), dict):
        return False
    try:
        return listing(folder) == rec["files"]
    except OSError:
        return False


def stamp_output(folder: str | Path, command: str) -> None:
    """Write the marker of ``command`` into ``folder`` (its current listing): done by ``commit``,
    and by a command that changes its own output afterwards (so the folder stays its own)."""
    rec = {"command": command, "generator": _generator(), "files": listing(folder)}
    (Path(folder) / MARKER).write_text(json.dumps(rec, indent=0))


def write_error(out: str | Path, e: OSError, what: str = "--out") -> OutputError:
    """The ``OutputError`` of a write to ``out`` that failed with ``e``."""
    name = errno.errorcode.get(e.errno or 0, "")
    why = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is used up",
           errno.EROFS: "the file system is read-only", errno.EACCES: "permission denied",
           errno.EPERM: "permission denied"}.get(e.errno, e.strerror or str(e))
    where = f" ({e.filename})" if getattr(e, "filename", None) else ""
    return OutputError(f"{what} {out}: cannot write there: {why} [{name}]{where}; nothing was replaced. Choose "
                       "a writable folder with free space")


def _describe_link(p: str) -> str:
    target = os.readlink(p)
    return f"a symbolic link to {target}" + ("" if os.path.exists(p) else " (which does not exist)")


def check_out(out: str | Path, *, command: str, inputs: Iterable[str | Path | None] = (),
              walks: Iterable[str | Path | None] = (), overwrite: bool = False, kind: str = "dir",
              own: Callable[[Path], bool] | None = None, what: str = "--out") -> Path:
    """Refuse an ``out`` that ``command`` may not write (module docstring) with an ``OutputError``
    naming it and what to do; return ``out`` as an absolute path.

    inputs : every file or folder the command reads (None entries are ignored).
    walks : those of ``inputs`` the command reads whole (a new ``out`` inside one is refused).
    kind : ``"dir"`` (``out`` is a folder) or ``"file"``.
    own : for commands that write into their folder in place: ``own(path)`` says an existing
        folder is theirs (default: the marker of ``command``, see ``is_own_output``)."""
    if kind not in ("dir", "file"):
        raise ValueError(f"kind must be 'dir' or 'file', got {kind!r}")
    p, real = _abs(out), _real(out)
    exists = os.path.lexists(p)
    walked = {_real(w) for w in walks if w is not None}
    for i in (x for x in inputs if x is not None):
        ri = _real(i)
        if real == ri:
            raise OutputError(f"{what} {out} is the input {i} of this command; a command never writes over what "
                              "it reads: choose another path")
        if _inside(ri, real):
            raise OutputError(f"{what} {out} holds the input {i} of this command; a command never replaces a "
                              "folder that holds what it reads: choose another path")
        if _inside(real, ri) and (exists or ri in walked or not os.path.isdir(ri)):
            why = ("a command never replaces anything inside what it reads" if exists else
                   "this command reads that folder whole and would read its own output")
            raise OutputError(f"{what} {out} lies inside the input {i} of this command; {why}: choose a path "
                              f"outside {i}")
    if not exists:
        return Path(p)
    if os.path.islink(p):
        if overwrite:
            return Path(p)
        raise OutputError(f"{what} {out} is {_describe_link(p)}; choose another path, or pass --overwrite to "
                          "replace the link (its target is left alone)")
    if kind == "dir":
        if not os.path.isdir(p):
            raise OutputError(f"{what} {out} is a file, and this command writes a folder: choose another path")
        if not any(os.scandir(p)):
            return Path(p)
        if own is not None:
            if own(Path(p)):
                return Path(p)
            raise OutputError(f"{what} {out} exists and is not an output of `gg-data {command}`; it writes only "
                              "into a new or empty folder or one it wrote: choose another path")
        if is_own_output(p, command) or overwrite:
            return Path(p)
        raise OutputError(f"{what} {out} exists and is not an unchanged output of `gg-data {command}`; choose "
                          "another path, or pass --overwrite to replace it (atomically)")
    if os.path.isdir(p):
        raise OutputError(f"{what} {out} is a folder, and this command writes a file: choose another path")
    if overwrite:
        return Path(p)
    raise OutputError(f"{what} {out} already exists; choose another path, or pass --overwrite to replace it "
                      "(atomically)")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(p: str) -> None:
    if os.path.isdir(p) and not os.path.islink(p):
        shutil.rmtree(p, ignore_errors=True)
    else:
        try:
            os.unlink(p)
        except FileNotFoundError:
            pass


def remove_stale_staging(out: str | Path) -> None:
    """Remove the staging siblings of ``out`` that a run no longer alive left behind."""
    p = Path(_abs(out))
    prefix = f".{p.stem if p.suffix else p.name}{STAGING}"
    try:
        entries = list(os.scandir(p.parent))
    except OSError:
        return
    for e in entries:
        if not e.name.startswith(prefix):
            continue
        pid = e.name[len(prefix):].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            _remove(e.path)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: str, b: str) -> bool:
    """Swap paths ``a`` and ``b`` atomically (Linux ``renameat2``); False where unsupported."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), b)


def _fsync_dir(d: str) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class Staged:
    """An output being written: ``path`` is the staging folder (created) or file (not created:
    the writer creates it) beside ``out``; ``commit()`` puts it in place of ``out``,
    ``discard()`` removes it. As a context manager it yields ``path``, commits on success and
    discards on an exception, turning an ``OSError`` into an ``OutputError``."""

    def __init__(self, out: Path, command: str, kind: str, check: dict):
        self.out, self.command, self.kind, self._check = out, command, kind, check
        token = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        if kind == "file":      # keep the suffix: writers pick the format by it (cv2, numpy, rerun)
            self.path = out.with_name(f".{out.stem if out.suffix else out.name}{STAGING}{token}{out.suffix}")
        else:
            self.path = out.with_name(f".{out.name}{STAGING}{token}")
        self.done = False
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            remove_stale_staging(out)
            if kind == "dir":
                self.path.mkdir()
            else:                                       # created now: a folder we cannot write fails here
                os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
        except OSError as e:
            raise write_error(out, e) from None

    def commit(self) -> Path:
        """Put the staging in place of ``out`` atomically (the checks run again first: nothing that
        appeared at ``out`` meanwhile is replaced unless the rule allows it). Returns ``out``."""
        check_out(self.out, command=self.command, kind=self.kind, **self._check)
        try:
            if self.kind == "file":
                fd = os.open(self.path, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            swap_in(self.path, self.out, command=self.command if self.kind == "dir" else None)
        except OSError as e:
            self.discard()
            raise write_error(self.out, e) from None
        self.done = True
        return self.out

    def discard(self) -> None:
        """Remove the staging (it holds only what this command wrote)."""
        if not self.done:
            _remove(os.fspath(self.path))

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, et, e, tb):
        if e is None:
            self.commit()
            return False
        self.discard()
        if isinstance(e, OSError) and not isinstance(e, GGDataError):
            raise write_error(self.out, e) from None
        return False


def swap_in(tmp: str | Path, out: str | Path, command: str | None = None) -> None:
    """Put the finished folder or file ``tmp`` (a sibling of ``out``) in place of ``out``: a
    rename where ``out`` is absent, an empty folder or (for a file) a file; else an atomic
    exchange (``renameat2``), or where the file system lacks it the old one renamed aside first;
    the old one is then removed. Folders get the marker of ``command`` first when it is given.
    No checks: the caller ran ``check_out``."""
    tmp, out = os.fspath(tmp), os.fspath(out)
    if command is not None and os.path.isdir(tmp):
        stamp_output(tmp, command)
    if not os.path.lexists(out) or (not os.path.isdir(tmp) and not os.path.isdir(out)):
        os.replace(tmp, out)
    elif os.path.isdir(out) and not os.path.islink(out) and not any(os.scandir(out)):
        os.replace(tmp, out)                             # over an empty folder: one rename
    elif _exchange(tmp, out):
        _remove(tmp)                                     # the old output, now at the staging name
    else:
        base = os.path.basename(out)
        aside = os.path.join(os.path.dirname(out), f".{base}{STAGING}{os.getpid()}-old-{uuid.uuid4().hex[:8]}")
        os.replace(out, aside)
        os.replace(tmp, out)
        _remove(aside)
    _fsync_dir(os.path.dirname(out) or ".")


def _generator() -> str:
    from goalgrasp_data import __version__

    return f"goalgrasp-data {__version__}"


def prepare_out(out: str | Path, *, command: str, inputs: Iterable[str | Path | None] = (),
                walks: Iterable[str | Path | None] = (), overwrite: bool = False, kind: str = "dir") -> Staged:
    """Check ``out`` (``check_out``) and open its staging: a ``Staged`` whose ``path`` the command
    writes (a new folder for ``kind="dir"``, a file name with ``out``'s suffix for ``"file"``)
    and whose ``commit()`` renames it into place."""
    inputs, walks = [i for i in inputs if i is not None], [w for w in walks if w is not None]
    p = check_out(out, command=command, inputs=inputs, walks=walks, overwrite=overwrite, kind=kind)
    return Staged(p, command, kind, {"inputs": inputs, "walks": walks, "overwrite": overwrite})


def writing(out: str | Path, what: str = "--out"):
    """A context manager turning an ``OSError`` raised inside it into the ``OutputError`` of
    ``out`` (for writers that are atomic themselves: temporary file, then ``os.replace``)."""
    return _Writing(out, what)


class _Writing:
    def __init__(self, out, what):
        self.out, self.what = out, what

    def __enter__(self):
        return self

    def __exit__(self, et, e, tb):
        if isinstance(e, OSError) and not isinstance(e, GGDataError):
            raise write_error(self.out, e, self.what) from None
        return False
