"""Reading image and array files we were handed, safely: the one place every reader of a PNG,
JPEG, TIFF or ``.npy`` (captures, foreign layouts, label sets, workspace masks, label imports)
goes through.

* **No path reaches OpenCV.** ``cv2.imread`` / ``cv2.imwrite`` crash the process (SIGSEGV) on a
  path that is not valid UTF-8 (a folder named with the bytes ``b'caps\\xff\\xfe'``), so files
  are opened by Python (``os.open`` takes any bytes) and OpenCV decodes or encodes bytes in
  memory (``cv2.imdecode`` / ``cv2.imencode``).
* **Sizes are checked from headers before anything is decoded or allocated.** A PNG's IHDR, a
  JPEG's SOF, a TIFF's first IFD, an OpenEXR's ``dataWindow`` and a ``.npy`` header give the
  size; more than ``max_pixels()`` pixels (``GG_DATA_MAX_PIXELS``, default 50 million) is
  refused with a message that names the variable that raises the limit. A file of another
  format is refused by name (OpenCV would pick a decoder from its content).
* **Only regular files are read**: a FIFO or a device named ``rgb.png`` is refused, never
  waited on (the file is opened non-blocking and checked with ``fstat``).

Every problem is a ``CaptureError`` naming the file.
"""

from __future__ import annotations

import math
import os
import stat
import struct
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import CaptureError

#: environment variable that raises (or lowers) the size limit, in pixels per image
MAX_PIXELS_ENV = "GG_DATA_MAX_PIXELS"
#: default limit: 4x the largest colour image of the RGB-D cameras we know (Azure Kinect DK
#: colour camera 4096x3072 = 12.6 MP, Azure Kinect DK hardware specification), and above 8K
#: video (7680x4320 = 33.2 MP); a 30000x30000 PNG (900 MP, 5 GB decoded) is refused
DEFAULT_MAX_PIXELS = 50_000_000
#: array values per pixel of the limit a ``.npy`` may hold (an RGBA image)
VALUES_PER_PIXEL = 4
#: bytes per pixel of the limit an image file may take on disk (an uncompressed 16-bit RGBA
#: image is 8; compressed files are smaller), plus a fixed allowance for metadata
FILE_BYTES_PER_PIXEL = 8
FILE_SLACK_BYTES = 16 << 20

#: the dtype kinds an array file may hold: bool, integers, floats, complex, fixed-width strings
#: (no objects, so no pickle; structured dtypes are refused too)
PLAIN_KINDS = "biufcSU"

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EXR_MAGIC = b"\x76\x2f\x31\x01"


def max_pixels() -> int:
    """The size limit in pixels: ``$GG_DATA_MAX_PIXELS`` (a positive integer) or 50 million."""
    v = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not v:
        return DEFAULT_MAX_PIXELS
    try:
        n = int(v)
    except ValueError:
        n = 0
    if n <= 0:
        from goalgrasp_data.errors import ConfigError

        raise ConfigError(f"{MAX_PIXELS_ENV}={v!r}: must be a positive whole number of pixels "
                          f"(default {DEFAULT_MAX_PIXELS})")
    return n


def _limit_hint(limit: int, need: int | None = None) -> str:
    """What the message says about the limit: its value, and the setting that lets the file in."""
    to = f"{MAX_PIXELS_ENV}={need}" if need else f"{MAX_PIXELS_ENV} higher"
    return f"the limit is {limit:,} pixels ({MAX_PIXELS_ENV}); if the file is what you meant, set {to}"


def _open_regular(path: str | Path | bytes) -> tuple[int, int]:
    """An open descriptor of a regular file and its size; a FIFO, socket or device is refused
    without blocking, a missing file named."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise CaptureError(_shown(path), "file is missing") from None
    except IsADirectoryError:
        raise CaptureError(_shown(path), "is a folder, not a file") from None
    except OSError as e:
        raise CaptureError(_shown(path), f"cannot be opened: {e.strerror}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) else \
            "a socket" if stat.S_ISSOCK(st.st_mode) else "a device"
        raise CaptureError(_shown(path), f"is {kind}, not a regular file; only regular files are read")
    os.set_blocking(fd, True)
    return fd, st.st_size


def _shown(path) -> Path:
    return Path(os.fsdecode(path)) if isinstance(path, bytes) else Path(path)


def read_file_bytes(path: str | Path, max_bytes: int | None = None, what: str = "file") -> bytes:
    """The bytes of a regular file, refused when larger than ``max_bytes``."""
    fd, size = _open_regular(path)
    try:
        if max_bytes is not None and size > max_bytes:
            raise CaptureError(_shown(path), f"{what} is {size:,} bytes, more than an image within the size limit "
                                             f"can take ({max_bytes:,} bytes); {_limit_hint(max_pixels())}")
        chunks, n = [], 0
        while True:
            b = os.read(fd, 1 << 22)
            if not b:
                break
            chunks.append(b)
            n += len(b)
            if max_bytes is not None and n > max_bytes:
                raise CaptureError(_shown(path), f"{what} grew beyond {max_bytes:,} bytes while being read")
        return b"".join(chunks)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------------------------
# image headers

def _jpeg_size(b: bytes) -> tuple[int, int] | None:
    """(width, height) from the first SOFn marker of a JPEG (ITU-T T.81, B.2.2)."""
    i, n = 2, len(b)
    while i + 4 <= n:
        if b[i] != 0xFF:
            return None
        marker = b[i + 1]
        if marker == 0xFF:                       # fill byte
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        if marker in (0xD9, 0xDA):                # end of image, or entropy-coded data before any SOF
            return None
        seg = struct.unpack(">H", b[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", b[i + 5:i + 9])
            return w, h
        i += 2 + seg
    return None


def _tiff_size(b: bytes) -> tuple[int, int] | None:
    """(width, height) from tags 256/257 of a TIFF's first IFD (TIFF 6.0; BigTIFF too)."""
    e = "<" if b[:2] == b"II" else ">"
    big = struct.unpack(e + "H", b[2:4])[0] == 43
    try:
        if big:
            off = struct.unpack(e + "Q", b[8:16])[0]
            count = struct.unpack(e + "Q", b[off:off + 8])[0]
            entry, start, vfmt = 20, off + 8, {3: "H", 4: "I", 16: "Q"}
        else:
            off = struct.unpack(e + "I", b[4:8])[0]
            count = struct.unpack(e + "H", b[off:off + 2])[0]
            entry, start, vfmt = 12, off + 2, {3: "H", 4: "I"}
        dims = {}
        for k in range(min(count, 4096)):
            p = start + k * entry
            tag, typ = struct.unpack(e + "HH", b[p:p + 4])
            if tag in (256, 257) and typ in vfmt:
                vo = p + (12 if big else 8)
                dims[tag] = struct.unpack(e + vfmt[typ], b[vo:vo + struct.calcsize(vfmt[typ])])[0]
        return (dims[256], dims[257]) if len(dims) == 2 else None
    except (struct.error, KeyError):
        return None


def _exr_size(b: bytes) -> tuple[int, int] | None:
    """(width, height) from the ``dataWindow`` attribute (box2i) of an OpenEXR header."""
    i, n = 8, len(b)
    while i < n and b[i] != 0:
        name_end = b.find(b"\0", i)
        type_end = b.find(b"\0", name_end + 1)
        if name_end < 0 or type_end < 0 or type_end + 5 > n:
            return None
        size = struct.unpack("<i", b[type_end + 1:type_end + 5])[0]
        v = type_end + 5
        if b[i:name_end] == b"dataWindow" and size == 16 and v + 16 <= n:
            x0, y0, x1, y1 = struct.unpack("<iiii", b[v:v + 16])
            return x1 - x0 + 1, y1 - y0 + 1
        if size < 0:
            return None
        i = v + size
    return None


def image_size(data: bytes) -> tuple[str, int, int] | None:
    """(format, width, height) read from an image's header, or None for a format outside
    PNG, JPEG, TIFF and OpenEXR or a header that does not parse."""
    if data[:8] == PNG_MAGIC and data[12:16] == b"IHDR" and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return "PNG", w, h
    if data[:3] == b"\xff\xd8\xff":
        wh = _jpeg_size(data)
        return None if wh is None else ("JPEG", *wh)
    if data[:4] in (b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"):
        wh = _tiff_size(data)
        return None if wh is None else ("TIFF", *wh)
    if data[:4] == EXR_MAGIC:
        wh = _exr_size(data)
        return None if wh is None else ("OpenEXR", *wh)
    return None


def check_image_bytes(path: str | Path, data: bytes, what: str = "image") -> tuple[str, int, int]:
    """The header's (format, width, height); refuses another format, a header that does not
    parse, and an image over the size limit (``max_pixels``), naming ``path``."""
    info = image_size(data)
    if info is None:
        raise CaptureError(_shown(path), f"{what} is not a PNG, JPEG, TIFF or OpenEXR file, or its header is "
                                         "damaged (cannot be decoded)")
    fmt, w, h = info
    limit = max_pixels()
    if w <= 0 or h <= 0:
        raise CaptureError(_shown(path), f"{what}: its {fmt} header declares {w}x{h} pixels (corrupt)")
    if w * h > limit:
        raise CaptureError(_shown(path), f"{what}: its {fmt} header declares {w}x{h} = {w * h:,} pixels, "
                                         f"more than the size limit; {_limit_hint(limit, w * h)}")
    return info


def _file_limit() -> int:
    return max_pixels() * FILE_BYTES_PER_PIXEL + FILE_SLACK_BYTES


def read_image(path: str | Path, flags: int | None = None, what: str = "image") -> np.ndarray:
    """Decode an image file (``cv2.imdecode`` with ``flags``, default ``IMREAD_UNCHANGED``;
    channels in OpenCV's BGR order) after checking its header (``check_image_bytes``). Any
    bytes in the path are fine: OpenCV never sees it."""
    import cv2

    data = read_file_bytes(path, _file_limit(), what)
    check_image_bytes(path, data, what)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED if flags is None else flags)
    except cv2.error:                             # e.g. OpenEXR, which this OpenCV build does not read
        img = None
    if img is None:
        raise CaptureError(_shown(path), f"{what} cannot be decoded (corrupt or truncated)")
    return img


def check_image_file(path: str | Path, what: str = "image") -> tuple[str, int, int]:
    """The header's (format, width, height) of an image file, read without decoding it
    (refused as ``check_image_bytes`` does)."""
    fd, size = _open_regular(path)
    try:
        if size > _file_limit():
            raise CaptureError(_shown(path), f"{what} is {size:,} bytes, more than an image within the size limit "
                                             f"can take; {_limit_hint(max_pixels())}")
        head = os.read(fd, 1 << 16)
        if head[:3] == b"\xff\xd8\xff" and _jpeg_size(head) is None:
            head += os.read(fd, size)            # a JPEG's SOF can follow large APPn segments
        elif head[:2] in (b"II", b"MM") and _tiff_size(head) is None:
            head += os.read(fd, size)            # a TIFF's IFD may sit anywhere
    finally:
        os.close(fd)
    return check_image_bytes(path, head, what)


def write_image(path: str | Path, img: np.ndarray, params: list[int] | None = None) -> None:
    """Encode ``img`` (OpenCV channel order) in the format of ``path``'s extension
    (``cv2.imencode``) and write the bytes with Python, so any bytes in the path are fine."""
    import cv2

    ext = os.path.splitext(os.fsdecode(path))[1].lower() or ".png"
    ok, buf = cv2.imencode(ext, img, params or [])
    if not ok:
        raise CaptureError(_shown(path), "could not be encoded as an image")
    try:
        with open(path, "wb") as f:
            f.write(buf.tobytes())
    except OSError as e:
        raise CaptureError(_shown(path), f"could not be written: {e.strerror}") from None


# ----------------------------------------------------------------------------------------------
# .npy

def load_npy(path: str | Path, what: str = "array") -> np.ndarray:
    """A ``.npy`` array, its header checked before anything is allocated: a plain dtype
    (``PLAIN_KINDS``: no objects, so no pickle), at most ``VALUES_PER_PIXEL * max_pixels()`` values, and a file
    that holds as many bytes as the header declares. Any bytes in the path are fine."""
    fd, size = _open_regular(path)
    with os.fdopen(fd, "rb") as f:
        head = _npy_checked_header(f, _shown(path), what, size)
        return _npy_body(f, *head, _shown(path), what)


def _npy_checked_header(f, where: Path, what: str, have: int):
    """(shape, fortran, dtype, count) of the ``.npy`` stream ``f`` positioned at its start, with
    ``have`` bytes in all; refused as ``load_npy`` refuses."""
    from numpy.lib import format as npf

    try:
        version = npf.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = npf.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = npf.read_array_header_2_0(f)
        else:
            raise ValueError(f"unknown .npy format version {version}")
    except (ValueError, EOFError, OSError, SyntaxError) as e:
        raise CaptureError(where, f"{what} cannot be read as a .npy array: {e}") from None
    if dtype.hasobject or dtype.kind not in PLAIN_KINDS:
        raise CaptureError(where, f"{what} has dtype {dtype}; only plain numbers and fixed-width strings are read "
                                  "(an object array would need pickle, which is never used)")
    count = math.prod(shape)
    limit = VALUES_PER_PIXEL * max_pixels()
    if count > limit:
        raise CaptureError(where, f"{what}: its .npy header declares shape {tuple(shape)} = {count:,} values, more than "
                                  f"the size limit of {limit:,} values ({VALUES_PER_PIXEL} per pixel); "
                                  f"{_limit_hint(max_pixels(), -(-count // VALUES_PER_PIXEL))}")
    need = count * dtype.itemsize
    left = have - f.tell()
    if left < need:
        raise CaptureError(where, f"{what}: its .npy header declares shape {tuple(shape)} {dtype} ({need:,} bytes) but "
                                  f"the file holds {max(left, 0):,} bytes after the header: truncated, or the header "
                                  "is wrong")
    return shape, fortran, dtype, count


def _npy_body(f, shape, fortran, dtype, count, where: Path, what: str) -> np.ndarray:
    need = count * dtype.itemsize
    buf = bytearray(need)
    if f.readinto(memoryview(buf)) != need:
        raise CaptureError(where, f"{what}: the file ended before the {need:,} bytes its header declares")
    return np.frombuffer(buf, dtype=dtype, count=count).reshape(shape, order="F" if fortran else "C")


def load_npz(source: str | Path | bytes, where: str | Path | None = None, what: str = "array") -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` (a path, or the file's bytes with ``where`` naming it in
    errors), every member's header checked as ``load_npy`` checks a file's, against the size
    its zip entry declares, before anything is allocated; a member that is not ``.npy`` is
    refused. Keys are the member names without ``.npy``, as ``np.load`` gives them."""
    import io
    import zipfile
    import zlib

    if isinstance(source, bytes):
        data, shown = source, Path(where or "arrays.npz")
    else:
        data, shown = read_file_bytes(source, VALUES_PER_PIXEL * max_pixels() * 8, what), _shown(source)
    try:
        z = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError) as e:
        raise CaptureError(shown, f"is not an .npz (zip of .npy arrays): {e}") from None
    out = {}
    with z:
        for info in z.infolist():
            if not info.filename.endswith(".npy"):
                raise CaptureError(shown, f"holds {info.filename!r}, which is not an array (.npy)")
            name = f"{what} {info.filename[:-4]!r}"
            try:
                with z.open(info) as f:
                    head = _npy_checked_header(f, shown, name, info.file_size)
                    out[info.filename[:-4]] = _npy_body(f, *head, shown, name)
            except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
                raise CaptureError(shown, f"{name} cannot be read: {type(e).__name__}: {e}") from None
    return out


# ----------------------------------------------------------------------------------------------
# meshes

#: mesh formats read from a capture (``write_capture`` stores PLY); parsed by trimesh from bytes,
#: so an OBJ's ``mtllib`` or any other reference to a further file is never opened
MESH_TYPES = ("ply", "obj", "stl", "off")
#: largest mesh file read (a scanned object of a few million faces as binary PLY is ~100 MB)
MAX_MESH_BYTES = 256 << 20


def read_mesh(path: str | Path, inside: str | Path | None = None, what: str = "mesh"):
    """A triangle mesh (trimesh, ``process=False``) from a regular file of at most
    ``MAX_MESH_BYTES`` in one of ``MESH_TYPES``; with ``inside``, the file (links resolved) must
    lie in that folder (a ``gt.json`` naming ``../../x.ply`` is refused). ``CaptureError``
    naming the file otherwise."""
    import io

    import trimesh

    p = Path(path)
    if inside is not None:
        root, real = os.path.realpath(inside), os.path.realpath(p)
        if os.path.commonpath([root, real]) != root:
            raise CaptureError(p, f"{what} lies outside {inside} (resolves to {real}); only files inside the "
                                  "capture are read")
    kind = p.suffix.lower().lstrip(".")
    if kind not in MESH_TYPES:
        raise CaptureError(p, f"{what} must be one of {', '.join('.' + t for t in MESH_TYPES)}")
    data = read_file_bytes(p, MAX_MESH_BYTES, what)
    try:
        m = trimesh.load(io.BytesIO(data), file_type=kind, force="mesh", process=False)
    except Exception as e:                       # noqa: BLE001 - any parser failure is a damaged file
        raise CaptureError(p, f"{what} cannot be read as {kind.upper()} ({type(e).__name__}: {e})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise CaptureError(p, f"{what} holds no triangles")
    return m
