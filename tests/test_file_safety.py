"""Files we are handed never crash, hang or exhaust the process (``goalgrasp_data.safe_read``):
a capture folder named with bytes that are not UTF-8, links out of a capture being imported,
a PNG or JPEG that declares 900 megapixels, a ``.npy`` header that lies, a FIFO named
``rgb.png``. Each is refused by name (or read), quickly; the commands run in subprocesses,
where a segmentation fault is an exit code and not the end of pytest."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from goalgrasp_data.errors import CaptureError
from goalgrasp_data.safe_read import MAX_PIXELS_ENV, check_image_bytes, load_npy, read_image
from goalgrasp_data.scene.capture_io import read_capture, write_capture

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]


def gg(*args, timeout=120, env=None):
    """``gg-data ARGS`` in a subprocess; arguments may be bytes (paths that are not UTF-8)."""
    args = [a if isinstance(a, bytes) else str(a) for a in args]
    return subprocess.run([str(BIN / "gg-data"), *args], capture_output=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


@pytest.fixture(scope="module")
def capture(tmp_path_factory, catalogue):
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    scene, meshes = make_scene(catalogue, SynthConfig(), seed=8, index=0, mix="single")
    d = tmp_path_factory.mktemp("cap") / "scene"
    write_capture(scene, d, meshes=meshes)
    return d


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# ------------------------------------------------------------------------------------------------
# names that are not UTF-8

def test_a_capture_folder_named_with_any_bytes_is_read_imported_and_labelled(capture, tmp_path):
    """b'caps\\xff\\xfe' as the folder of captures and b'scene\\xff' as a capture: cv2.imread
    and cv2.imwrite on such a path end the process with SIGSEGV (exit 139, on every rerun);
    the capture now reads, imports (`import --from ours`) and writes a label set (`rcv labels`)."""
    root = os.fsencode(tmp_path) + b"/caps\xff\xfe"
    os.mkdir(root)
    cap = root + b"/scene\xff"
    _copy(capture, Path(os.fsdecode(cap)))
    import cv2

    s = read_capture(os.fsdecode(cap))
    ws = np.zeros(s.depth.shape, np.uint8)
    ws[100:-100, 100:-100] = 255
    with open(cap + b"/workspace_mask.png", "wb") as f:             # read by scene.workspace.read_mask
        f.write(cv2.imencode(".png", ws)[1].tobytes())
    s = read_capture(os.fsdecode(cap))
    assert s.rgb.shape == (s.camera.height, s.camera.width, 3) and s.name == os.fsdecode(b"scene\xff")
    assert s.workspace is not None and s.workspace.mask.sum() == (ws > 0).sum()
    r = gg("import", cap, "--from", "ours", "--out", root + b"/copy\xfe")
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    copy = read_capture(os.fsdecode(root + b"/copy\xfe"))
    assert np.array_equal(copy.depth, s.depth) and np.array_equal(copy.rgb, s.rgb)
    r = gg("grasps", cap, "--boxes", "gt", "--out", root + b"/grasps\xff.npz", timeout=300)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert os.path.isfile(root + b"/grasps\xff.npz")
    r = gg("plane", cap, "--out", root + b"/plane\xff.png", timeout=300)        # writes a picture there
    assert r.returncode in (0, 3) and os.path.isfile(root + b"/plane\xff.png"), (r.returncode, r.stderr[-2000:])
    # a folder of captures, and captures, with names that are not UTF-8 (the label set's images
    # are named after the captures)
    caps2 = os.fsencode(tmp_path) + b"/set\xff"
    os.mkdir(caps2)
    for i in range(2):
        _copy(capture, Path(os.fsdecode(caps2 + b"/scene\xfe%d" % i)))
    labels = os.fsencode(tmp_path) + b"/labels\xff"                  # and a label set named so
    r = gg("rcv", "labels", caps2, "--out", labels, timeout=300)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert os.path.isfile(labels + b"/labels.json")
    import yaml

    for view in ("front", "top", "side"):                               # YAML text cannot hold the name:
        with open(labels + b"/" + view.encode() + b"/data.yaml") as f:  # no path:, and it reads back
            data = yaml.safe_load(f)
        assert "path" not in data and data["train"].startswith("images/"), data


def test_build_dataset_of_captures_in_a_folder_named_with_any_bytes(capture, tmp_path):
    """build-dataset hashes a capture's folder name as its bytes: it builds and resumes (it raised
    UnicodeEncodeError on every run)."""
    proj = os.fsencode(tmp_path) + b"/proj\xff"
    os.mkdir(proj)
    for i in range(2):
        _copy(capture, Path(os.fsdecode(proj + b"/caps/scene%d" % i)))
    with open(proj + b"/p.yaml", "w") as f:
        f.write('schema_version: "1.0"\nname: b\nseed: 0\nboxes: gt\nsource: {kind: captures, path: caps}\n')
    for want in (b"built 2 scenes", b"2 already there"):
        r = gg("build-dataset", "--pipeline", proj + b"/p.yaml", "--out", proj + b"/ds", "-q", timeout=600)
        assert r.returncode == 0 and want in r.stdout + r.stderr, (r.returncode, r.stderr[-2000:])


def test_an_error_about_a_file_with_any_bytes_names_it(tmp_path):
    """A damaged image in a folder named with bytes is refused with a message, not a crash."""
    d = os.fsencode(tmp_path) + b"/bad\xff"
    os.mkdir(d)
    with open(d + b"/rgb.png", "wb") as f:
        f.write(b"\x89PNG not really")
    with pytest.raises(CaptureError, match="cannot be decoded"):
        read_image(os.fsdecode(d + b"/rgb.png"))
    r = gg("import", d + b"/rgb.png", "--from", "generic", "--depth", d + b"/depth.png", "--intrinsics",
           d + b"/k.json", "--out", tmp_path / "out")
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert b"rgb.png" in r.stderr and b"cannot be decoded" in r.stderr and b"Traceback" not in r.stderr


# ------------------------------------------------------------------------------------------------
# symbolic links in `import --from ours`

def test_import_never_follows_a_link_out_of_the_capture(capture, tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("outside")
    src = _copy(capture, tmp_path / "src")
    (src / "notes.txt").symlink_to(secret)
    out = tmp_path / "copy"
    r = gg("import", src, "--from", "ours", "--out", out)
    assert r.returncode == 2, r.stderr
    err = r.stderr.decode()
    assert f"{src / 'notes.txt'}: is a symbolic link to {secret}, outside the capture" in err, err
    assert "Traceback" not in err and not out.exists() and not list(tmp_path.glob(".copy*"))
    # a link out of the capture in a subfolder, to a folder
    (src / "notes.txt").unlink()
    (src / "meshes" / "more").symlink_to(tmp_path)
    r = gg("import", src, "--from", "ours", "--out", out)
    assert r.returncode == 2 and b"meshes/more: is a symbolic link to" in r.stderr, r.stderr
    assert not out.exists()


def test_import_of_a_capture_with_a_self_link_is_refused_by_name(capture, tmp_path):
    """`self -> .` made shutil.copytree recurse until it failed with a shutil.Error traceback."""
    src = _copy(capture, tmp_path / "src")
    (src / "self").symlink_to(".")
    r = gg("import", src, "--from", "ours", "--out", tmp_path / "copy")
    err = r.stderr.decode()
    assert r.returncode == 2 and f"{src / 'self'}: is a symbolic link to a folder" in err, err
    assert "Traceback" not in err and not (tmp_path / "copy").exists()


def test_a_link_to_a_file_inside_the_capture_is_copied_as_that_file(capture, tmp_path):
    src = _copy(capture, tmp_path / "src")
    (src / "labels_v2.json").write_text("{}")
    (src / "labels.json").symlink_to("labels_v2.json")
    r = gg("import", src, "--from", "ours", "--out", tmp_path / "copy")
    assert r.returncode == 0, r.stderr
    got = tmp_path / "copy" / "labels.json"
    assert not got.is_symlink() and got.read_text() == "{}"


def test_a_fifo_in_a_capture_is_refused_not_waited_on(capture, tmp_path):
    src = _copy(capture, tmp_path / "src")
    os.mkfifo(src / "pipe")
    r = gg("import", src, "--from", "ours", "--out", tmp_path / "copy", timeout=60)
    assert r.returncode == 2 and b"pipe: is a FIFO, not a regular file" in r.stderr, r.stderr
    # and a FIFO under an image's name is refused by the reader
    fifo = tmp_path / "rgb.png"
    os.mkfifo(fifo)
    with pytest.raises(CaptureError, match="is a FIFO, not a regular file"):
        read_image(fifo)


# ------------------------------------------------------------------------------------------------
# decompression bombs and lying headers

def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def bomb_png(w: int = 30000, h: int = 30000) -> bytes:
    """A PNG that declares w x h RGB pixels: the header chunk and a small zlib stream (it need
    not decode; a real one of 2.6 MB inflates to 2.7 GB)."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"\0" * 100_000))
            + _chunk(b"IEND", b""))


def bomb_jpeg(w: int = 60000, h: int = 15000) -> bytes:
    app0 = b"JFIF\0\x01\x01\0\0\x01\0\x01\0\0"
    sof = struct.pack(">BHHB", 8, h, w, 3) + b"\x01\x11\0\x02\x11\x01\x03\x11\x01"
    return (b"\xff\xd8" + b"\xff\xe0" + struct.pack(">H", len(app0) + 2) + app0
            + b"\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof + b"\xff\xd9")


def test_a_png_declaring_900_megapixels_is_refused_from_its_header(capture, tmp_path):
    """A 2.6 MB PNG of 30000x30000 px cost 5.35 GB and 25.7 s before the error; it is now
    refused from its IHDR, naming the variable that raises the limit."""
    src = _copy(capture, tmp_path / "src")
    (src / "rgb.png").write_bytes(bomb_png())
    with pytest.raises(CaptureError, match=rf"30000x30000 = 900,000,000 pixels.*{MAX_PIXELS_ENV}") as e:
        read_capture(src)
    assert e.value.path == src / "rgb.png"
    r = gg("import", src / "rgb.png", "--from", "generic", "--depth", src / "depth.png", "--intrinsics",
           src / "camera.json", "--out", tmp_path / "out")
    err = r.stderr.decode()
    assert r.returncode == 2 and f"{src / 'rgb.png'}: image: its PNG header declares 30000x30000" in err, err
    assert MAX_PIXELS_ENV in err and "Traceback" not in err
    r = gg("grasps", src, "--boxes", "gt", "--out", tmp_path / "g.npz")
    assert r.returncode != 0 and r.returncode > 0 and MAX_PIXELS_ENV.encode() in r.stderr, r.stderr[-2000:]


def test_a_jpeg_declaring_900_megapixels_is_refused_from_its_sof():
    with pytest.raises(CaptureError, match=r"JPEG header declares 60000x15000"):
        check_image_bytes("rgb.jpg", bomb_jpeg())
    assert check_image_bytes("rgb.jpg", bomb_jpeg(640, 480)) == ("JPEG", 640, 480)


def test_the_limit_is_the_variable_it_names(tmp_path, monkeypatch):
    import cv2

    p = tmp_path / "small.png"
    ok, buf = cv2.imencode(".png", np.zeros((20, 30, 3), np.uint8))
    p.write_bytes(buf.tobytes())
    assert read_image(p).shape == (20, 30, 3)
    monkeypatch.setenv(MAX_PIXELS_ENV, "100")
    with pytest.raises(CaptureError, match=rf"30x20 = 600 pixels.*the limit is 100 pixels \({MAX_PIXELS_ENV}\).*set {MAX_PIXELS_ENV}=600"):
        read_image(p)
    monkeypatch.setenv(MAX_PIXELS_ENV, "600")
    assert read_image(p).shape == (20, 30, 3)
    monkeypatch.setenv(MAX_PIXELS_ENV, "lots")
    from goalgrasp_data.errors import ConfigError

    with pytest.raises(ConfigError, match=f"{MAX_PIXELS_ENV}='lots': must be a positive whole number"):
        read_image(p)


def _npy_header(shape, dtype="<f8") -> bytes:
    import io

    from numpy.lib import format as npf

    b = io.BytesIO()
    npf.write_array_header_1_0(b, {"descr": dtype, "fortran_order": False, "shape": shape})
    return b.getvalue()


def test_a_lying_npy_header_is_refused_before_anything_is_allocated(tmp_path):
    """A header claiming (200000, 200000) float64 (320 GB) ended in a MemoryError traceback."""
    lie = tmp_path / "depth.npy"
    lie.write_bytes(_npy_header((200000, 200000)) + b"\0" * 1000)
    with pytest.raises(CaptureError, match=rf"shape \(200000, 200000\) = 40,000,000,000 values.*{MAX_PIXELS_ENV}"):
        load_npy(lie)
    short = tmp_path / "short.npy"
    short.write_bytes(_npy_header((480, 640)) + b"\0" * 1000)
    with pytest.raises(CaptureError, match=r"\(2,457,600 bytes\) but the file holds 1,000 bytes"):
        load_npy(short)
    objs = tmp_path / "objs.npy"
    np.save(objs, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(CaptureError, match="only plain numbers and fixed-width strings.*pickle"):
        load_npy(objs)
    good = tmp_path / "good.npy"
    a = np.arange(12, dtype=">i4").reshape(3, 4)
    np.save(good, np.asfortranarray(a))
    assert np.array_equal(load_npy(good), a)
    # through the command: exit 2 with the message, no traceback
    import cv2

    rgb = tmp_path / "rgb.png"
    rgb.write_bytes(cv2.imencode(".png", np.zeros((480, 640, 3), np.uint8))[1].tobytes())
    k = tmp_path / "k.json"
    k.write_text(json.dumps({"fx": 500, "fy": 500, "cx": 320, "cy": 240}))
    r = gg("import", rgb, "--from", "generic", "--depth", lie, "--intrinsics", k, "--out", tmp_path / "out")
    err = r.stderr.decode()
    assert r.returncode == 2 and f"{lie}: array: its .npy header declares shape (200000, 200000)" in err, err
    assert "Traceback" not in err and "MemoryError" not in err


def test_a_graspnet_meta_file_declaring_a_huge_matrix_is_refused(tmp_path):
    import scipy.io

    from goalgrasp_data.scene.foreign_io import _read_graspnet_meta

    p = tmp_path / "0000.mat"
    scipy.io.savemat(p, {"intrinsic_matrix": np.zeros((300, 300)), "factor_depth": np.array([[1000.0]])},
                     do_compression=True)
    with pytest.raises(CaptureError, match=r"declares intrinsic_matrix of shape \(300, 300\)"):
        _read_graspnet_meta(p)


def test_npz_members_with_lying_headers_are_refused(tmp_path):
    """A model's weights file (rcv.weights.read_arrays) or a grasps .npz (eval-grasps) whose
    member declares (200000, 200000) float32: a MemoryError traceback before, a named refusal now."""
    import io
    import zipfile

    from numpy.lib import format as npf

    from goalgrasp_data.errors import ConfigError
    from goalgrasp_data.grasp.evaluate import read_external_grasps
    from goalgrasp_data.rcv.weights import read_arrays
    from goalgrasp_data.safe_read import load_npz

    b = io.BytesIO()
    npf.write_array_header_1_0(b, {"descr": "<f4", "fortran_order": False, "shape": (200000, 200000)})
    lie = tmp_path / "front.npz"
    with zipfile.ZipFile(lie, "w") as z:
        z.writestr("model.0.conv.weight.npy", b.getvalue() + b"\0" * 1000)
    with pytest.raises(ConfigError, match=r"tensor 'model.0.conv.weight': its .npy header declares shape \(200000, 200000\)"):
        read_arrays(lie)
    grasps = tmp_path / "grasps.npz"
    with zipfile.ZipFile(grasps, "w") as z:
        z.writestr("poses.npy", b.getvalue() + b"\0" * 1000)
    with pytest.raises(CaptureError, match=f"grasps 'poses': its .npy header declares shape.*{MAX_PIXELS_ENV}"):
        read_external_grasps(grasps)
    good = tmp_path / "good.npz"
    np.savez_compressed(good, poses=np.tile(np.eye(4), (3, 1, 1)), width=np.full(3, 0.05), convention="graspnet")
    d = load_npz(good)
    assert d["poses"].shape == (3, 4, 4) and str(d["convention"]) == "graspnet"
    with zipfile.ZipFile(tmp_path / "odd.npz", "w") as z:
        z.writestr("run.py", "print(1)")
    with pytest.raises(CaptureError, match="'run.py', which is not an array"):
        load_npz(tmp_path / "odd.npz")


def test_review_of_a_grasps_npz_with_a_lying_header_is_refused(capture, tmp_path):
    """`review CAPTURE --grasps G.npz` read G with np.load: a member declaring (200000, 200000)
    float32 was a MemoryError traceback; it is refused by name from its header now."""
    import io
    import zipfile

    from numpy.lib import format as npf

    b = io.BytesIO()
    npf.write_array_header_1_0(b, {"descr": "<f4", "fortran_order": False, "shape": (200000, 200000)})
    from goalgrasp_data.synth.catalogue import load_catalogue

    g = tmp_path / "grasps.npz"
    np.savez(g, width=np.zeros(1), depth=np.zeros(1), score=np.zeros(1), filter_bits=np.zeros(1, np.int64),
             object_offsets=np.array([0, 1]), objects_category=np.array([load_catalogue().names()[0]]),
             objects_confidence=np.ones(1), objects_box_center_cam=np.zeros((1, 3)),
             objects_box_size=np.full((1, 3), 0.05), objects_box_R_cam=np.eye(3)[None])
    with zipfile.ZipFile(g, "a") as z:                # every other member a valid grasps file has
        z.writestr("poses.npy", b.getvalue() + b"\0" * 1000)
    r = gg("review", capture, "--grasps", g, "--out", tmp_path / "x.rrd")
    err = r.stderr.decode()
    assert r.returncode == 2, (r.returncode, err[-2000:])
    assert f"{g}: grasps 'poses': its .npy header declares shape (200000, 200000)" in err and MAX_PIXELS_ENV in err, err
    assert "Traceback" not in err and not (tmp_path / "x.rrd").exists()


def test_ground_truth_meshes_are_read_from_inside_the_capture_only(capture, tmp_path):
    """eval-grasps and build-dataset's analytic quality handed gt.json's ``mesh`` path to
    trimesh.load: ``../x.ply`` read a file outside the capture. The mesh is now read from bytes
    (safe_read.read_mesh): inside the capture, a regular file, a known format, size-checked."""
    import trimesh

    from goalgrasp_data.grasp.evaluate import load_scene_meshes
    from goalgrasp_data.safe_read import read_mesh

    src = _copy(capture, tmp_path / "src")
    scene = read_capture(src)
    got = load_scene_meshes(src, scene)
    first = src / scene.gt.objects[0].mesh
    ref = trimesh.load(first, force="mesh", process=False)
    assert np.array_equal(read_mesh(first).vertices, ref.vertices) and np.array_equal(got[0][1], ref.faces)
    outside = tmp_path / "outside.ply"
    outside.write_bytes(first.read_bytes())
    gt = json.loads((src / "gt.json").read_text())
    gt["objects"][0]["mesh"] = "../outside.ply"
    (src / "gt.json").write_text(json.dumps(gt))
    with pytest.raises(CaptureError, match="mesh lies outside .* only files inside the capture are read"):
        load_scene_meshes(src, read_capture(src))
    (src / "meshes" / "x.glb").write_bytes(b"glTF")
    with pytest.raises(CaptureError, match=r"mesh must be one of \.ply"):
        read_mesh(src / "meshes" / "x.glb")
    (src / "meshes" / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999\n")
    with pytest.raises(CaptureError, match="bad.ply: mesh cannot be read as PLY|holds no triangles"):
        read_mesh(src / "meshes" / "bad.ply")


def test_rcv_train_into_a_folder_named_with_any_bytes(capture, tmp_path):
    """ultralytics writes its paths into YAML, which raised UnicodeEncodeError on an --out named
    b'm\\xfe' (captures in b'set\\xff' are fine: ultralytics sees only our links); its data and
    runs now go to a temporary folder of their own, removed afterwards."""
    import glob
    import tempfile

    from goalgrasp_data.rcv.train import train_rcv

    caps = os.fsencode(tmp_path) + b"/set\xff"
    os.mkdir(caps)
    for i in range(2):
        _copy(capture, Path(os.fsdecode(caps + b"/scene%d" % i)))
    r = gg("rcv", "labels", caps, "--out", tmp_path / "ls", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    before = set(glob.glob(os.path.join(tempfile.gettempdir(), "gg-data-rcv-train-*")))
    out = os.fsdecode(os.fsencode(tmp_path) + b"/m\xfe")
    m = train_rcv(tmp_path / "ls", out, epochs=1, imgsz=64, batch=8, views=("front",))
    assert m["views"] == ["front"] and {"front.npz", "manifest.json"} <= set(os.listdir(out))
    assert set(glob.glob(os.path.join(tempfile.gettempdir(), "gg-data-rcv-train-*"))) == before
    assert sorted(os.listdir(tmp_path)) == sorted(os.fsdecode(n) for n in (b"ls", b"m\xfe", b"set\xff"))
