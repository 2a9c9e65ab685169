"""Inference imports only what it runs: ``gg-data rcv detect``, ``gg-data grasps`` and
``gg-data plane`` on a capture, each in a fresh interpreter, load neither torch, torchvision,
ultralytics, onnx nor trimesh once the ONNX export of the shipped model is cached (the first
run on a machine exports it with torch, README). The catalogue knows its meshes' parameters
without building them (trimesh)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from goalgrasp_data.scene.capture_io import write_capture
from goalgrasp_data.synth.compose import SynthConfig, make_scene

HEAVY = ("torch", "torchvision", "ultralytics", "onnx", "trimesh")

#: runs ``gg-data ARGS...`` (the console script's ``main``) in this interpreter and writes the
#: heavy modules then in ``sys.modules`` and the exit status to the file named first
WRAPPER = """
import json, sys
out, args = sys.argv[1], sys.argv[2:]
sys.argv = ["gg-data", *args]
from goalgrasp_data.cli import main
code = 0
try:
    main()
except SystemExit as e:
    code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
heavy = sorted(m for m in sys.modules if m.split(".")[0] in %r)
open(out, "w").write(json.dumps({"code": code, "heavy": heavy}))
""" % (HEAVY,)


@pytest.fixture(scope="module")
def capture(tmp_path_factory, catalogue):
    """A 640x480 synthetic capture, and the shipped model's ONNX exports in the test cache."""
    from goalgrasp_data.rcv.detect import RCVModel

    scene, _ = make_scene(catalogue, SynthConfig(), 997, 2)
    folder = write_capture(scene, tmp_path_factory.mktemp("light") / "cap")
    model = RCVModel()
    for v in model.views:                     # exports each view once (torch, in this process)
        model._model(v)
    return folder


def _run(tmp_path, *args) -> dict:
    rec = tmp_path / "modules.json"
    env = {k: v for k, v in os.environ.items() if k != "GG_DATA_RCV_BACKEND"}
    r = subprocess.run([sys.executable, "-c", WRAPPER, str(rec), *map(str, args)], capture_output=True, text=True,
                       env=env, timeout=600)
    assert rec.is_file(), r.stderr
    out = json.loads(rec.read_text())
    assert out["code"] == 0, r.stderr
    out["stderr"] = r.stderr
    return out


@pytest.mark.parametrize("command", ["rcv detect", "grasps", "plane"])
def test_inference_loads_no_training_stack(capture, tmp_path, command):
    extra = {"rcv detect": ["--out", tmp_path / "boxes.json", "--profile"],
             "grasps": ["--out", tmp_path / "g.npz", "--profile"], "plane": ["--json"]}[command]
    out = _run(tmp_path, *command.split(), capture, *extra)
    assert out["heavy"] == [], f"gg-data {command} imported {out['heavy']}"
    if command == "rcv detect":
        assert json.loads((tmp_path / "boxes.json").read_text())
    if "--profile" in extra:                          # the seconds per stage, on stderr
        rows = [ln for ln in out["stderr"].splitlines() if ln.startswith("profile: ")]
        assert any("start-up" in ln for ln in rows) and any("write" in ln for ln in rows), out["stderr"]
        assert all(ln.rstrip().endswith(" s") for ln in rows), rows


def test_catalogue_mesh_parameters_are_the_builders():
    """``catalogue.MESH_PARAMS`` (read without trimesh) names every builder and exactly the sizes
    each reads: the builder runs on them, and fails without any one of them."""
    from goalgrasp_data.synth.catalogue import MESH_KINDS, MESH_PARAMS
    from goalgrasp_data.synth.meshes import MESH_BUILDERS, build_mesh

    assert sorted(MESH_BUILDERS) == list(MESH_KINDS)
    mid = {"x": 0.05, "y": 0.04, "z": 0.03, "diameter": 0.05, "height": 0.08, "wall": 0.004, "handle": 0.02,
           "lid": 0.01, "length": 0.12, "bend_deg": 30.0, "taper": 0.5, "inner_diameter": 0.02,
           "outer_diameter": 0.04, "width": 0.01, "head_diameter": 0.01, "head_length": 0.004}
    for kind, params in MESH_PARAMS.items():
        mesh = build_mesh(kind, {k: mid[k] for k in params})
        assert len(mesh.vertices) and np.isfinite(mesh.vertices).all(), kind
        for k in params:
            with pytest.raises(KeyError):
                build_mesh(kind, {q: mid[q] for q in params if q != k})
