"""The committed real captures (tests/data/real, NOTICE.md) through the commands a user runs first:
``gg-data plane``, ``gg-data rcv detect`` and ``gg-data grasps``, with the shipped model.

No command crashes on any of them: each exits 0, or 2 with a message (a refused plane). The plane
is right (within 2 deg and 10 mm of the capture's hand reference, reference.json) or refused with
its picture; never silently wrong. ``rcv detect`` and ``grasps`` run on half-resolution copies
(every second depth pixel, the colour image resized, K scaled), ``rcv detect`` itself on one
capture of each source and its code with one loaded model on the others, so a capture takes
seconds.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main

REAL = Path(__file__).parent / "data" / "real"
CAPTURES = sorted(p.name for p in REAL.iterdir() if (p / "reference.json").is_file())
MAX_DEG, MAX_MM = 2.0, 10.0


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_the_real_captures_are_there():
    assert len(CAPTURES) >= 17


@pytest.mark.parametrize("name", CAPTURES)
def test_plane_is_right_or_refused_with_its_picture(name, tmp_path):
    pic = tmp_path / "plane.png"
    r = cli("plane", str(REAL / name), "--out", str(pic), "--json")
    assert r.exit_code in (0, 2), (r.exit_code, r.output, r.stderr)
    assert pic.is_file()                              # the fit, or the candidates of a refusal
    if r.exit_code == 2:
        assert "--pick" in r.stderr and "--crop" in r.stderr, r.stderr
        return
    T = np.array(json.loads(r.stdout)["table_from_cam"])
    ref = json.loads((REAL / name / "reference.json").read_text())["plane_cam"]
    deg = np.degrees(np.arccos(np.clip(abs(T[2, :3] @ np.array(ref["normal"])), -1.0, 1.0)))
    assert deg <= MAX_DEG and abs(T[2, 3] - ref["offset_m"]) * 1000 <= MAX_MM, (deg, T[2, 3], ref["offset_m"])


def _half(name: str, out: Path) -> Path:
    """A half-resolution copy of a real capture in ``out`` (metres depth, every second pixel),
    with the table plane of the full-resolution capture (``table_from_cam_of``) where it is not
    refused: the plane is the plane test's business, the copy's fewer points may not settle it."""
    import cv2

    from goalgrasp_data.errors import GGDataError
    from goalgrasp_data.scene.capture_io import read_capture, write_capture
    from goalgrasp_data.scene.points import table_from_cam_of

    s = read_capture(REAL / name)
    c = s.camera
    try:
        c = c.with_table(table_from_cam_of(s))
    except GGDataError:
        pass
    K = np.array(c.K, float)
    K[:2, :2] /= 2.0
    K[:2, 2] = (K[:2, 2] + 0.5) / 2.0 - 0.5
    depth = np.ascontiguousarray(s.depth[::2, ::2])
    H, W = depth.shape
    rgb = cv2.resize(s.rgb, (W, H), interpolation=cv2.INTER_AREA)
    cam = replace(c, K=K, width=W, height=H)
    small = replace(s, rgb=rgb, depth=depth, camera=cam, instance_mask=None)
    return write_capture(small, out / name)


@pytest.fixture(scope="module")
def model():
    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.synth.catalogue import load_catalogue

    m = RCVModel()
    m.use_catalogue(load_catalogue())
    return m


def _check_boxes(doc: dict) -> None:
    for o in doc["objects"]:                          # a box has points and says how far to trust it
        if "box_table" in o:
            assert o["n_points"] > 0 and o["boxed_by"] in ("network", "points")
            assert o["support"] is None or 0.0 <= o["support"] <= 1.0
            if o["category"].startswith("unknown:"):
                assert o["boxed_by"] == "points" and o["source"] == "blob"
        else:
            assert o["stop"]


#: ``rcv detect`` itself on one capture of each source (each call loads the model: seconds);
#: the others run its code in-process with one model (``_detect``)
CLI_DETECT = {"6dof_mustard", "arc_parallel_0", "apc_shelf_14", "arc_suction_tote"}


def _detect(cap: Path, out: Path, model) -> str | None:
    """What ``gg-data rcv detect CAP --out OUT`` does, with a loaded ``model``: the boxes JSON
    written, or the message of a refusal (the plane)."""
    from goalgrasp_data.errors import GGDataError
    from goalgrasp_data.rcv.detect import detections_to_json, kept_summary
    from goalgrasp_data.rcv.workspace import detect_in_workspace
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.scene.points import table_from_cam_of
    from goalgrasp_data.scene.workspace import resolve_workspace

    scene = read_capture(cap)
    try:
        T = table_from_cam_of(scene)
    except GGDataError as e:
        return str(e)
    ws = resolve_workspace(scene, None)
    dets, _ = detect_in_workspace(scene, model, T, ws)
    data = detections_to_json(dets, T)
    out.write_text(json.dumps(data))
    assert kept_summary(dets).startswith(f"kept {sum('box_table' in o for o in data['objects'])} box")
    return None


@pytest.mark.parametrize("name", CAPTURES)
def test_detect_and_grasps_do_not_crash(name, tmp_path, model):
    cap = _half(name, tmp_path)
    boxes = tmp_path / "boxes.json"
    if name in CLI_DETECT:
        r = cli("rcv", "detect", str(cap), "--out", str(boxes))
        assert r.exit_code in (0, 2), (r.exit_code, r.output, r.stderr)
        refused = r.stderr if r.exit_code == 2 else None
        if not refused:
            assert "kept " in r.stdout and " box" in r.stdout
    else:
        refused = _detect(cap, boxes, model)
    if refused:                                       # the plane is refused: named, no box file
        assert "plane" in refused and not boxes.exists(), refused
        return
    _check_boxes(json.loads(boxes.read_text()))
    g = tmp_path / "grasps.npz"
    r = cli("grasps", str(cap), "--boxes", str(boxes), "--out", str(g))
    assert r.exit_code == 0, (r.output, r.stderr)
    assert g.is_file()


def test_grasps_on_rcv_boxes_do_not_crash(tmp_path):
    """``grasps`` with its default box source (RCV, the shipped model) on a real tote."""
    cap = _half("arc_parallel_1", tmp_path)
    r = cli("grasps", str(cap), "--out", str(tmp_path / "g.npz"))
    assert r.exit_code == 0, (r.output, r.stderr)
