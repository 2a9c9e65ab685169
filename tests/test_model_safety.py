"""Loading a model folder never runs code from it (issue 16, finding 3).

Each malicious file is a real payload: a pickle whose ``__reduce__`` calls ``os.system("touch
MARKER")``. ``test_payloads_are_live`` proves each one does create its marker when loaded the
unsafe way; every other test hands it to an entry point and asserts the marker is absent and the
error names the problem.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import shlex
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.errors import ConfigError
from goalgrasp_data.rcv.detect import DEFAULT_MODEL, RCVModel

VIEWS = ("front", "top", "side", "classify")


class _Touch:
    """Unpickling this runs ``touch marker``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(self.marker)}",))


def raw_pickle(marker: Path) -> bytes:
    """A legacy (non-zip) pickle file, as ``torch.save`` wrote before zip files."""
    return pickle.dumps({"model": _Touch(marker), "train_args": {"imgsz": 64}}, protocol=2)


def torch_zip(marker: Path) -> bytes:
    """A current ``torch.save`` file (a zip holding ``data.pkl``) whose pickle runs the command."""
    import torch

    buf = io.BytesIO()
    torch.save({"model": _Touch(marker), "train_args": {"imgsz": 64}}, buf)
    return buf.getvalue()


def npz_object_array(marker: Path) -> bytes:
    """An ``.npz`` whose one member is an object array: ``np.load(allow_pickle=True)`` unpickles it."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        member = io.BytesIO()
        np.save(member, np.array([_Touch(marker)], dtype=object), allow_pickle=True)
        z.writestr("model.0.conv.conv.weight.npy", member.getvalue())
    return buf.getvalue()


PAYLOADS = {"raw_pickle": raw_pickle, "torch_zip": torch_zip, "npz_object_array": npz_object_array}
UNSAFE_LOAD = {
    "raw_pickle": "import pickle,sys; pickle.load(open(sys.argv[1],'rb'))",
    "torch_zip": "import torch,sys; torch.load(sys.argv[1], weights_only=False)",
    "npz_object_array": "import numpy,sys; z=numpy.load(sys.argv[1], allow_pickle=True); [z[k] for k in z.files]",
}


@pytest.mark.parametrize("kind", sorted(PAYLOADS))
def test_payloads_are_live(tmp_path, kind):
    """The payloads are not duds: loaded the unsafe way, each creates its marker."""
    marker = tmp_path / "ran"
    f = tmp_path / "payload"
    f.write_bytes(PAYLOADS[kind](marker))
    subprocess.run([sys.executable, "-c", UNSAFE_LOAD[kind], str(f)], capture_output=True, timeout=120)
    assert marker.exists()


def legacy_folder(root: Path, marker: Path) -> Path:
    """A model folder as ``rcv train`` wrote it before: pickled ``{view}.pt`` (here each one a
    payload) and a manifest without ``weights_format``."""
    d = root / "legacy_model"
    d.mkdir()
    m = json.loads((DEFAULT_MODEL / "manifest.json").read_text())
    m.pop("weights_format"), m.pop("weights")
    (d / "manifest.json").write_text(json.dumps(m))
    for v in VIEWS:
        (d / f"{v}.pt").write_bytes(raw_pickle(marker) if v == "side" else torch_zip(marker))
    return d


def swapped_folder(root: Path, marker: Path, view: str, kind: str) -> Path:
    """The shipped model with ``{view}.npz`` replaced by a payload, and the manifest's sha256
    updated to match (whoever swaps the file can edit the manifest too)."""
    import hashlib

    d = root / f"model_{view}_{kind}"
    shutil.copytree(DEFAULT_MODEL, d)
    data = PAYLOADS[kind](marker)
    (d / f"{view}.npz").write_bytes(data)
    m = json.loads((d / "manifest.json").read_text())
    m["weights"][view]["sha256"] = hashlib.sha256(data).hexdigest()
    (d / "manifest.json").write_text(json.dumps(m))
    return d


def test_legacy_folder_is_refused_not_loaded(tmp_path):
    marker = tmp_path / "ran"
    d = legacy_folder(tmp_path, marker)
    with pytest.raises(ConfigError, match=r"pickled ultralytics checkpoints .*convert-model") as e:
        RCVModel(d)
    assert "classify.pt" in str(e.value) and "front.pt" in str(e.value)
    assert not marker.exists()


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("kind", sorted(PAYLOADS))
def test_swapped_weights_file_is_refused_not_loaded(tmp_path, view, kind):
    marker = tmp_path / "ran"
    d = swapped_folder(tmp_path, marker, view, kind)
    with pytest.raises(ConfigError, match=rf"{view}\.npz: .*(not a tensors-only|not arrays|not a readable)"):
        RCVModel(d)
    assert not marker.exists()


def test_lazy_load_refuses_a_file_swapped_after_opening(tmp_path):
    """A file swapped after the folder was opened (and checked) is refused by its hash at load."""
    from goalgrasp_data.rcv.weights import load_yolo

    marker = tmp_path / "ran"
    d = tmp_path / "m"
    shutil.copytree(DEFAULT_MODEL, d)
    model = RCVModel(d)
    (d / "front.npz").write_bytes(torch_zip(marker))
    with pytest.raises(ConfigError, match="sha256"):
        model._model("front")
    m = dict(model.manifest["weights"]["front"], sha256=None)
    with pytest.raises(ConfigError, match="not arrays"):
        load_yolo(d, "front", m)
    assert not marker.exists()


def test_manifest_cannot_name_another_architecture(tmp_path):
    """The architecture is a name from an allow-list, built from ultralytics' own yaml: a model
    yaml (whose ``activation`` ultralytics would eval) is never read from the folder."""
    d = tmp_path / "m"
    shutil.copytree(DEFAULT_MODEL, d)
    (d / "yolov8n.yaml").write_text("activation: __import__('os').system('touch ran')\n")
    m = json.loads((d / "manifest.json").read_text())
    m["weights"]["front"]["arch"] = "yolov8n-evil.yaml"
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ConfigError, match="architecture 'yolov8n-evil.yaml'"):
        RCVModel(d)
    m["weights"]["front"]["arch"] = "yolov8n.yaml"
    (d / "manifest.json").write_text(json.dumps(m))
    cwd = os.getcwd()
    os.chdir(d)                                  # a yolov8n.yaml in the working directory is not read
    try:
        RCVModel(d)._model("front")
    finally:
        os.chdir(cwd)
    assert not (d / "ran").exists()


@pytest.fixture(scope="module")
def one_scene(tmp_path_factory):
    from goalgrasp_data.synth.runner import run_synth

    root = tmp_path_factory.mktemp("scene")
    run_synth(root / "s", 1, seed=5, mix=(("multi", 1.0),), progress=False)
    return root / "s"


def _entry_points(scenes: Path, model: Path, tmp: Path) -> dict[str, list[str]]:
    pipe = tmp / "pipe.yaml"
    pipe.write_text("schema_version: '1.0'\nname: evil\nseed: 0\nsource: {kind: synth, scenes: 1}\n"
                    f"boxes: rcv\nmodel: {json.dumps(str(model))}\n")
    scene = str(next(scenes.glob("scene_*")))
    return {
        "rcv detect": ["rcv", "detect", scene, "--model", str(model), "--out", str(tmp / "b.json")],
        "rcv eval": ["rcv", "eval", str(scenes), "--model", str(model)],
        "grasps": ["grasps", scene, "--model", str(model), "--out", str(tmp / "g.npz")],
        "build-dataset": ["build-dataset", "--pipeline", str(pipe), "--out", str(tmp / "ds")],
        "label": ["label", str(scenes), "--model", str(model), "--port", "1"],
    }


@pytest.mark.parametrize("folder", ["legacy", "swapped"])
@pytest.mark.parametrize("entry", ["rcv detect", "rcv eval", "grasps", "build-dataset", "label"])
def test_no_entry_point_runs_a_model_file(tmp_path, one_scene, folder, entry):
    marker = tmp_path / "ran"
    d = legacy_folder(tmp_path, marker) if folder == "legacy" else swapped_folder(tmp_path, marker, "front", "torch_zip")
    args = _entry_points(one_scene, d, tmp_path)[entry]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2, res.output
    want = "convert-model" if folder == "legacy" else "front.npz: holds"
    assert want in res.output, res.output
    assert not marker.exists()


def test_labeller_app_factory_refuses_the_folder(tmp_path, one_scene):
    from goalgrasp_data.label.app import create_app

    marker = tmp_path / "ran"
    for d in (legacy_folder(tmp_path, marker), swapped_folder(tmp_path, marker, "classify", "npz_object_array")):
        with pytest.raises(ConfigError, match="convert-model|classify.npz"):
            create_app(one_scene, model_dir=d)
    assert not marker.exists()


def test_convert_model_asks_before_unpickling(tmp_path):
    marker = tmp_path / "ran"
    d = legacy_folder(tmp_path, marker)
    res = CliRunner().invoke(main, ["rcv", "convert-model", str(d), "--out", str(tmp_path / "new")])
    assert res.exit_code == 2 and "unpickles" in res.output and "--i-trust-this-model" in res.output
    res = CliRunner().invoke(main, ["rcv", "convert-model", str(d), "--out", str(tmp_path / "new")], input="n\n")
    assert res.exit_code == 2
    assert not marker.exists() and not (tmp_path / "new").exists()


def test_convert_model_gives_the_same_network(tmp_path, monkeypatch):
    """A legacy folder of real ultralytics checkpoints (random weights, saved as ultralytics saves
    them: the module in float16 plus train_args), converted with the command: each view's network
    gives bit-identical outputs to ultralytics' own load of its ``.pt`` (fused and channels-last as
    ``load_yolo`` leaves ours), and predictions match. On the PyTorch forward: the ONNX Runtime
    one agrees to float32 noise, not bits (tests/test_rcv_runtime.py)."""
    import copy

    monkeypatch.setenv("GG_DATA_RCV_BACKEND", "torch")

    import torch

    from goalgrasp_data.rcv.train import MODEL_YAMLS, setup_ultralytics
    from goalgrasp_data.rcv.weights import bundled_yaml

    setup_ultralytics()
    from ultralytics import YOLO

    src = tmp_path / "old"
    src.mkdir()
    classes = ["mug", "apple", "pen"]
    sizes = {"front": 64, "top": 64, "side": 64, "classify": 96}
    torch.manual_seed(0)
    for v in VIEWS:
        net = YOLO(str(bundled_yaml(MODEL_YAMLS[v], len(classes), tmp_path / "arch"))).model
        for p in net.parameters():                      # not the initial values: trained-looking weights
            p.data.add_(torch.randn_like(p) * 0.05)
        net.names = dict(enumerate(classes))
        torch.save({"model": copy.deepcopy(net).half(), "ema": None, "train_args": {"imgsz": sizes[v]}},
                   src / f"{v}.pt")
    (src / "manifest.json").write_text(json.dumps({"views": list(VIEWS), "classes": classes, "imgsz": sizes,
                                                   "model_yamls": {v: MODEL_YAMLS[v] for v in VIEWS}}))
    res = CliRunner().invoke(main, ["rcv", "convert-model", str(src), "--out", str(tmp_path / "new"),
                                    "--i-trust-this-model"])
    assert res.exit_code == 0, res.output
    from goalgrasp_data.outputs import MARKER    # the output marker (README "Conventions")

    assert sorted(p.name for p in (tmp_path / "new").iterdir() if p.name != MARKER) == [
        "classify.npz", "front.npz", "manifest.json", "side.npz", "top.npz"]
    model = RCVModel(tmp_path / "new")
    rng = np.random.default_rng(3)
    for v in VIEWS:
        old = YOLO(str(src / f"{v}.pt"))
        old.model.fuse(verbose=False)                   # as ultralytics' predict would, and load_yolo does
        old.model.to(memory_format=torch.channels_last)
        new = model._model(v)
        x = torch.rand(2, 3, sizes[v], sizes[v], generator=torch.Generator().manual_seed(1))
        with torch.no_grad():
            a, b = old.model(x), new.model(x)
        a, b = (a[0], b[0]) if isinstance(a, (list, tuple)) else (a, b)
        assert torch.equal(a, b), v
        img = rng.integers(0, 255, (sizes[v], sizes[v], 3), dtype=np.uint8)
        pa = old.predict(img, imgsz=sizes[v], conf=0.2, verbose=False, device="cpu")[0]
        pb = new.predict(img, imgsz=sizes[v], conf=0.2, verbose=False, device="cpu")[0]
        if v == "classify":
            assert torch.equal(pa.probs.data, pb.probs.data)
        else:
            ba, bb = (pa.obb, pb.obb) if v == "top" else (pa.boxes, pb.boxes)
            assert torch.equal(ba.data, bb.data), v
