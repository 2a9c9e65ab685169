"""A built wheel carries what the default job needs: the labelling front end, the pipelines and
catalogue, the schemas and the shipped RCV model (not only an editable checkout does)."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def test_wheel_ships_data_and_finds_it(tmp_path):
    out = tmp_path / "wheel"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out), str(ROOT)],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = out.glob("goalgrasp_data-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    for f in ("goalgrasp_data/_shipped/annotate/index.html", "goalgrasp_data/_shipped/annotate/app.js",
              "goalgrasp_data/_shipped/pipelines/categories.yaml", "goalgrasp_data/_shipped/pipelines/smoke.yaml",
              "goalgrasp_data/_shipped/schemas/labels/rcv_labels.v1.schema.json",
              "goalgrasp_data/_shipped/schemas/dataset/hdf5.v1.json",
              "goalgrasp_data/models/rcv_default/front.npz", "goalgrasp_data/models/rcv_default/manifest.json"):
        assert f in names, f
    site = tmp_path / "site"
    zipfile.ZipFile(whl).extractall(site)
    probe = """
import goalgrasp_data, sys
from pathlib import Path
assert Path(goalgrasp_data.__file__).is_relative_to(Path(sys.argv[1])), goalgrasp_data.__file__
from goalgrasp_data.synth.catalogue import load_catalogue
from goalgrasp_data.schemas import load_schema
from goalgrasp_data.dataset.pipeline import load_pipeline
from goalgrasp_data.label.app import ANNOTATE_DIR
from goalgrasp_data.rcv.detect import RCVModel
assert len(load_catalogue().names()) == 15
assert load_schema("labels/rcv_labels.v1")["$id"].endswith("rcv_labels.v1")
load_pipeline("smoke")
assert (ANNOTATE_DIR / "index.html").is_file() and "_shipped" in str(ANNOTATE_DIR)
assert RCVModel().classes
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", probe, str(site)], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path, env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stdout[-1500:] + r.stderr[-3000:]
    subprocess.run(["rm", "-rf", str(ROOT / "build")], check=False)
