"""A dataset holding ``unknown:<shape_class>`` objects (boxes RCV fitted to points no class
explains, ``rcv.passes.unknown``): built from a capture whose boxes file names one, it validates,
``info`` counts it, ``export graspnet`` writes its grasps under object id -1 and the torch
loaders read it; a class id -1 on a catalogue name, or an unknown name whose shape class is not
the one it names, is still refused."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from goalgrasp_data.dataset.pipeline import load_pipeline
from goalgrasp_data.dataset.reader import DatasetReader, dataset_info, validate_dataset
from goalgrasp_data.dataset.runner import build_dataset
from goalgrasp_data.rcv.detect import Detection, detections_to_json
from goalgrasp_data.scene.capture_io import write_capture

REPO = Path(__file__).resolve().parents[1]
GG = [str(Path(sys.executable).with_name("gg-data"))]


@pytest.fixture(scope="module")
def built(tmp_path_factory, catalogue):
    """A one-capture dataset (``boxes: file``) whose boxes file names the first object
    ``unknown:cylinder`` and the others by their class."""
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    base = tmp_path_factory.mktemp("unknown")
    scene, meshes = make_scene(catalogue, SynthConfig(), seed=21, index=0, mix="multi")
    cap = base / "captures" / "cap_0"
    write_capture(scene, cap, meshes=meshes)
    objs = scene.gt.objects
    assert len(objs) >= 2
    dets = [Detection("unknown:cylinder" if i == 0 else o.category, 0.9, np.array([0.0, 0, 10, 10]),
                      o.box_table, None, 2, "converged") for i, o in enumerate(objs)]
    (cap / "boxes.json").write_text(json.dumps(detections_to_json(dets, scene.camera.table_from_cam)))
    pf = base / "pipe.yaml"
    pf.write_text(yaml.safe_dump({"schema_version": "1.0", "name": "unknown-boxes", "seed": 3,
                                  "source": {"kind": "captures", "path": "captures"}, "boxes": "file",
                                  "store": {"quality": False}}))
    out = base / "ds"
    rep = build_dataset(load_pipeline(pf), out, progress=False)
    assert rep.built == ["cap_0"], rep.failed
    return out, len(objs)


def test_unknown_objects_are_stored_validated_and_counted(built):
    out, k = built
    r = DatasetReader(out)
    _, a = r.scene("cap_0")
    cats = [c.decode() for c in a["objects/category"]]
    assert cats.count("unknown:cylinder") == 1 and len(cats) == k
    j = cats.index("unknown:cylinder")
    assert a["objects/class_id"][j] == -1 and a["objects/shape_class"][j].decode() == "cylinder"
    assert np.all(np.delete(a["objects/class_id"], j) >= 0)
    # the category record names the unknown: categories beside the catalogue's
    assert "unknown:cylinder" in r.unknown_categories()
    assert r.unknown_categories()["unknown:cylinder"] == "cylinder"
    assert not any(c.startswith("unknown:") for c in r.categories())   # class ids index the catalogue only
    assert validate_dataset(out) == []
    res = subprocess.run(GG + ["validate", str(out)], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    info = dataset_info(out)
    assert info["objects_per_category"]["unknown:cylinder"] == 1
    assert info["unknown_objects"] == {"unknown:cylinder": 1}
    assert info["objects_per_shape_class"]["cylinder"] >= 1
    r.close()


def test_unknown_objects_export_and_load(built, tmp_path):
    from goalgrasp_data.dataset.export import export_graspnet
    from goalgrasp_data.dataset.loader import ObjectDataset, SceneDataset

    out, _ = built
    r = DatasetReader(out)
    _, a = r.scene("cap_0")
    j = [c.decode() for c in a["objects/category"]].index("unknown:cylinder")
    off = a["objects/grasp_offsets"]
    acc = a["grasps/filter_bits"] == 0
    n_unknown = int(acc[off[j]:off[j + 1]].sum())
    assert n_unknown > 0                                   # the unknown box got accepted grasps
    n = export_graspnet(out, tmp_path / "gn", progress=False)
    rows = np.load(tmp_path / "gn" / "cap_0" / "kinect" / "0000.npy")
    assert n["grasps"] == len(rows) == int(acc.sum())
    # GraspNet object id: the class id, -1 for an unknown: object (no object model)
    assert int((rows[:, 16] == -1).sum()) == n_unknown
    assert json.loads((tmp_path / "gn" / "categories.json").read_text()) == r.categories()
    unk = json.loads((tmp_path / "gn" / "unknown_categories.json").read_text())
    assert unk == {"object_id": -1, "categories": {"unknown:cylinder": "cylinder"}}
    s = SceneDataset(out)[0]
    assert int(s["objects/class_id"][j]) == -1
    items = [ObjectDataset(out)[i] for i in range(len(ObjectDataset(out)))]
    assert sorted(int(it["class_id"]) for it in items).count(-1) == 1
    r.close()


def _edit(src: Path, dst: Path, name: str, fn):
    """A copy of dataset ``src`` at ``dst`` with scene cap_0's dataset ``name`` replaced by ``fn(old)``."""
    shutil.copytree(src, dst)
    shard = next((dst / "shards").glob("shard-*.h5"))
    with h5py.File(shard, "r+") as f:
        g = f["scenes/cap_0"]
        new = fn(g[name][()])
        attrs = dict(g[name].attrs)
        del g[name]
        g[name] = new
        for k, v in attrs.items():
            g[name].attrs[k] = v
    return dst


def test_validate_still_refuses_bad_class_ids(built, tmp_path):
    out, _ = built

    def cat_to_minus_one(c):          # a catalogue object with class id -1
        c = c.copy()
        c[np.flatnonzero(c >= 0)[0]] = -1
        return c

    bad = validate_dataset(_edit(out, tmp_path / "a", "objects/class_id", cat_to_minus_one))
    assert any("objects/class_id" in p and "-1" in p and "unknown:" in p for p in bad), bad

    def wrong_shape(s):               # unknown:cylinder stored with shape class box
        s = s.copy()
        s[s == b"cylinder"] = b"box"
        return s

    bad = validate_dataset(_edit(out, tmp_path / "b", "objects/shape_class", wrong_shape))
    assert any("objects/shape_class" in p and "unknown:cylinder" in p for p in bad), bad
