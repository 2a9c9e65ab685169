"""User catalogues (pipelines/examples/my_objects.yaml): a class needs only its shape class; bad
entries are refused naming file, category and field; synthetic scenes need meshes; a catalogue's
box_size_m ranges become RCV's size prior; a model trained with another catalogue is refused;
`gg-data grasps --boxes FILE --catalogue` generates grasps per the user's shape classes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.rcv.detect import DEFAULT_MODEL, RCVModel, class_scores
from goalgrasp_data.resources import data_dir
from goalgrasp_data.synth.catalogue import load_catalogue

MY_OBJECTS = data_dir("pipelines") / "examples" / "my_objects.yaml"
BIN = Path(sys.executable).parent
BOX = "    size: {x: [0.05, 0.06], y: [0.05, 0.06], z: [0.05, 0.06]}\n"


def _write(tmp_path, body: str, name="cat.yaml") -> Path:
    p = tmp_path / name
    p.write_text("categories:\n" + body)
    return p


def test_example_catalogue_has_new_classes_and_ranges(catalogue):
    mine = load_catalogue(MY_OBJECTS)
    assert len(mine.names()) >= 5 and not set(mine.names()) & set(catalogue.names())
    assert {str(mine[n].shape_class) for n in mine.names()} >= {"box", "sphere", "cylinder", "tool"}
    assert all(mine[n].box_size_m is not None and mine[n].mesh for n in mine.names())
    assert mine.path == MY_OBJECTS and mine.record()["sha256"] != catalogue.record()["sha256"]
    # the synthetic catalogue is one such file, unchanged: no ranges, every class a mesh
    assert len(catalogue.names()) == 15 and catalogue.size_prior() == {}
    catalogue.require_meshes()


def test_a_class_needs_only_its_shape_class(tmp_path):
    p = _write(tmp_path, "  drill:\n    shape_class: tool\n  bin:\n    shape_class: container\n"
                         "    grasp: {open_top: true, wall_m: 0.004}\n    mass: {kg: 0.3}\n"
                         "    box_size_m: {low: [0.30, 0.20, 0.10], high: [0.40, 0.30, 0.15]}\n")
    cat = load_catalogue(p)
    assert cat.names() == ["bin", "drill"]
    assert cat["drill"].mesh is None and cat["drill"].size == {} and cat["drill"].box_size_m is None
    assert cat["bin"].grasp == {"open_top": True, "wall_m": 0.004}
    assert cat["bin"].box_size_m == ((0.30, 0.20, 0.10), (0.40, 0.30, 0.15))
    # a mass without a mesh is spread over the mid-range box
    d, _ = cat["bin"].density_kg_m3()
    assert d == pytest.approx(0.3 / (0.35 * 0.25 * 0.125))
    with pytest.raises(ConfigError, match=rf"{p}: categories \['bin', 'drill'\] have no mesh.*synthetic scenes"):
        cat.require_meshes()


@pytest.mark.parametrize("body, match", [
    ("  drill:\n    shape_class: hammer\n", r"categories\.drill\.shape_class 'hammer' is not one of \['box'"),
    ("  drill:\n    mesh: box\n" + BOX, r"categories\.drill: missing shape_class"),
    ("  drill:\n    shape_class: tool\n    colour: [1, 0, 0]\n", r"categories\.drill: unknown keys \['colour'\]"),
    ("  drill:\n    shape_class: tool\n    mesh: box\n", r"categories\.drill: gives mesh but no size"),
    ("  drill:\n    shape_class: tool\n" + BOX, r"categories\.drill: gives size but no mesh"),
    ("  drill:\n    shape_class: tool\n    mesh: drill\n" + BOX, r"categories\.drill\.mesh 'drill' is not one of"),
    ("  drill:\n    shape_class: tool\n    box_size_m: {low: [0.1, 0.2, 0.05], high: [0.2, 0.3, 0.06]}\n",
     r"categories\.drill\.box_size_m\.low \[0\.1, 0\.2, 0\.05\] is not sorted large to small"),
    ("  drill:\n    shape_class: tool\n    box_size_m: {low: [0.3, 0.2, 0.05], high: [0.2, 0.1, 0.04]}\n",
     r"categories\.drill\.box_size_m: low .* must be <= high"),
    ("  drill:\n    shape_class: tool\n    box_size_m: {low: [0.3, 0.2], high: [0.4, 0.3]}\n",
     r"categories\.drill\.box_size_m\.low: .*three box sides"),
    ("  drill:\n    shape_class: tool\n    box_size_m: [0.1, 0.2]\n", r"categories\.drill\.box_size_m must be \{low"),
    ("  drill:\n    shape_class: tool\n    colours: [[2, 0, 0]]\n", r"categories\.drill\.colours must be"),
    ("  drill:\n    shape_class: tool\n    grasp: [open_top]\n", r"categories\.drill\.grasp must be a mapping"),
    ("  drill:\n    shape_class: tool\n    mass: {kg: 0}\n", r"categories\.drill\.mass must be"),
    ("  power drill:\n    shape_class: tool\n", r"category name 'power drill' must be a word"),
    ("  " + "d" * 33 + ":\n    shape_class: tool\n", r"category name 'd{33}' must be a word of at most 32"),
    ("  drill: tool\n", r"categories\.drill must be a mapping"),
])
def test_bad_entries_name_file_category_and_field(tmp_path, body, match):
    p = _write(tmp_path, body)
    with pytest.raises(ConfigError, match=rf"{p}.*{match}"):
        load_catalogue(p)


def test_synthesis_refuses_a_catalogue_without_meshes(tmp_path):
    p = _write(tmp_path, "  drill:\n    shape_class: tool\n  crate:\n    shape_class: box\n    mesh: box\n" + BOX)
    res = subprocess.run([str(BIN / "gg-data"), "synth", "--out", str(tmp_path / "s"), "--scenes", "1",
                          "--catalogue", str(p), "--quiet"], capture_output=True, text=True)
    assert res.returncode == 2
    assert str(p) in res.stderr and "['drill'] have no mesh" in res.stderr and "crate" not in res.stderr
    assert not list((tmp_path / "s").glob("scene_*"))
    # a pipeline whose source is synthetic is refused before any scene is built
    pipe = tmp_path / "p.yaml"
    pipe.write_text(f"schema_version: '1.0'\nname: t\nseed: 1\nboxes: gt\n"
                    f"source: {{kind: synth, scenes: 2, catalogue: {p.name}}}\n")
    res = subprocess.run([str(BIN / "gg-data"), "build-dataset", "--pipeline", str(pipe), "--out", str(tmp_path / "ds"),
                          "--quiet"], capture_output=True, text=True)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "['drill'] have no mesh" in res.stderr and "synthetic source" in res.stderr


def test_box_size_range_becomes_the_size_prior():
    mine = load_catalogue(MY_OBJECTS)
    pr = mine.size_prior()["marker"]
    lo, hi = np.log([0.110, 0.017, 0.017]), np.log([0.130, 0.020, 0.020])
    assert np.allclose(pr["log_mean"], (lo + hi) / 2, atol=1e-5)
    assert np.allclose(pr["log_std"], (hi - lo) / np.sqrt(12), atol=1e-5)
    assert pr["n"] == 0 and pr["source"] == "catalogue"


def _model(tmp_path, classes, size_prior=None, record=None) -> Path:
    shipped = json.loads((DEFAULT_MODEL / "manifest.json").read_text())
    d = tmp_path / "model"
    d.mkdir(exist_ok=True)
    for v in ("front", "top", "side"):
        shutil.copyfile(DEFAULT_MODEL / f"{v}.npz", d / f"{v}.npz")
    m = {"views": ["front", "top", "side"], "classes": list(classes), "weights_format": shipped["weights_format"],
         "weights": {v: shipped["weights"][v] for v in ("front", "top", "side")}}
    if size_prior is not None:
        m["size_prior"] = size_prior
    if record is not None:
        m["catalogue"] = record
    (d / "manifest.json").write_text(json.dumps(m))
    return d


def test_catalogue_range_changes_the_class_vote(tmp_path):
    """Labelled boxes that put 'drill' at a marker's size (a mislabelled set): the box of a marker
    votes drill on the labels' prior, marker once the catalogue's ranges replace it."""
    labels_prior = {"drill": {"log_mean": np.log([0.12, 0.0185, 0.0185]).tolist(), "log_std": [0.05] * 3, "n": 20},
                    "marker": {"log_mean": np.log([0.18, 0.065, 0.065]).tolist(), "log_std": [0.05] * 3, "n": 20}}
    m = RCVModel(_model(tmp_path, ["drill", "marker"], labels_prior))
    size = np.array([0.121, 0.018, 0.0185])                    # a marker's box
    votes = np.array([0.5, 0.5])                               # the views cannot tell
    assert m.classes[int(np.argmax(class_scores(votes, size, m.size_prior, m.classes)))] == "drill"
    m.use_catalogue(load_catalogue(MY_OBJECTS))
    assert m.size_prior_source == {"drill": "catalogue", "marker": "catalogue"}
    assert m.classes[int(np.argmax(class_scores(votes, size, m.size_prior, m.classes)))] == "marker"
    # a class the catalogue gives no range keeps the labels' prior
    p = _write(tmp_path, "  drill:\n    shape_class: tool\n  marker:\n    shape_class: tool\n"
                         "    box_size_m: {low: [0.110, 0.017, 0.017], high: [0.130, 0.020, 0.020]}\n")
    m2 = RCVModel(_model(tmp_path, ["drill", "marker"], labels_prior))
    m2.use_catalogue(load_catalogue(p))
    assert m2.size_prior["drill"] == labels_prior["drill"] and m2.size_prior_source["drill"] == "labels"


@pytest.fixture(scope="module")
def synth_cap(tmp_path_factory):
    """A capture of the synthetic catalogue's objects."""
    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    scene, meshes = make_scene(load_catalogue(), SynthConfig(), seed=3, index=0, mix="single")
    folder = tmp_path_factory.mktemp("cat") / "cap"
    write_capture(scene, folder, meshes=meshes)
    return folder


def test_model_trained_with_another_catalogue_is_refused(tmp_path, synth_cap):
    mine = load_catalogue(MY_OBJECTS)
    rec = mine.record()
    d = _model(tmp_path, rec["classes"], record=rec)
    RCVModel(d).use_catalogue(mine)                            # the same record: accepted
    # a class missing from the catalogue given
    p = tmp_path / "fewer.yaml"
    p.write_text(MY_OBJECTS.read_text().replace("  drill:\n", "  drill_x:\n"))
    with pytest.raises(ConfigError) as e:
        RCVModel(d).use_catalogue(load_catalogue(p))
    msg = str(e.value)
    assert str(d) in msg and str(p) in msg
    assert "classes ['drill'] are missing from the catalogue" in msg and "classes ['drill_x'] are not in the model" in msg
    assert "pass the catalogue it was trained with" in msg and "retrain" in msg
    # another shape class
    p2 = tmp_path / "shape.yaml"
    p2.write_text(MY_OBJECTS.read_text().replace("  orange:\n    shape_class: sphere", "  orange:\n    shape_class: box"))
    with pytest.raises(ConfigError, match=r"shape classes differ \(orange: sphere -> box\)"):
        RCVModel(d).use_catalogue(load_catalogue(p2))
    # the CLI says the same (here: the default catalogue) and writes nothing
    res = subprocess.run([str(BIN / "gg-data"), "rcv", "detect", str(synth_cap), "--model", str(d), "--out",
                          str(tmp_path / "b.json")], capture_output=True, text=True)
    assert res.returncode == 2 and "trained with another catalogue than" in res.stderr
    assert "categories.yaml" in res.stderr and not (tmp_path / "b.json").exists()


def test_model_without_a_record_needs_its_classes_in_the_catalogue(tmp_path, catalogue):
    m = RCVModel()                                             # the shipped model records no catalogue
    assert "catalogue" not in m.manifest
    m.use_catalogue(catalogue)
    with pytest.raises(ConfigError, match=rf"are not in the catalogue {MY_OBJECTS}; .*--catalogue"):
        RCVModel().use_catalogue(load_catalogue(MY_OBJECTS))


def test_rcv_detect_refuses_a_catalogue_without_the_models_classes(tmp_path, synth_cap):
    res = subprocess.run([str(BIN / "gg-data"), "rcv", "detect", str(synth_cap), "--catalogue", str(MY_OBJECTS),
                          "--out", str(tmp_path / "b.json")], capture_output=True, text=True)
    assert res.returncode == 2 and str(MY_OBJECTS) in res.stderr and "are not in the catalogue" in res.stderr
    assert not (tmp_path / "b.json").exists()


#: the grasp kinds each shape class's generator makes (grasp.generators)
KINDS_OF = {"box": {"box_face"}, "sphere": {"sphere", "sphere_fingertip"},
            "cylinder": {"cylinder_side", "cylinder_cap", "cylinder_axial"}, "tool": {"tool_top", "tool_side"}}


def test_grasps_from_a_boxes_file_with_a_user_catalogue(tmp_path):
    """End to end: a synthetic capture of the user's objects, its boxes as `rcv detect` writes
    them, and `gg-data grasps --boxes FILE.json --catalogue my_objects.yaml`: every object gets
    the grasps of its user shape class; without --catalogue the file's classes are refused."""
    from goalgrasp_data.grasp.graspset import KINDS
    from goalgrasp_data.rcv.detect import Detection, detections_to_json
    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    mine = load_catalogue(MY_OBJECTS)
    scene, meshes = make_scene(mine, SynthConfig(), seed=4, index=0, mix="multi")
    cap = tmp_path / "cap"
    write_capture(scene, cap, meshes=meshes)
    objs = scene.gt.objects
    assert len(objs) >= 3 and all(o.category in mine.names() for o in objs)
    dets = [Detection(o.category, 0.9, np.array([0.0, 0, 10, 10]), o.box_table, None, 2, "converged") for o in objs]
    f = tmp_path / "boxes.json"
    f.write_text(json.dumps(detections_to_json(dets, scene.camera.table_from_cam)))
    out = tmp_path / "g.npz"
    res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", str(f), "--catalogue", str(MY_OBJECTS),
                          "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    d = np.load(out)
    ids = d["objects_id"].tolist()
    assert ids == list(range(1, len(objs) + 1))
    for i, o in zip(ids, objs, strict=True):
        kinds = {KINDS[k] for k in d["kind"][d["object_id"] == i]}
        want = KINDS_OF[str(mine[o.category].shape_class)]
        assert kinds and kinds <= want, (o.category, kinds)
    res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", str(f), "--out", str(tmp_path / "x.npz")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "is not in the catalogue" in res.stderr and "--catalogue" in res.stderr
    # a catalogue of real objects (shape classes only, no meshes) gives the same grasps
    import yaml

    bare = {"categories": {n: {"shape_class": str(mine[n].shape_class)} for n in mine.names()}}
    (tmp_path / "bare.yaml").write_text(yaml.safe_dump(bare))
    res = subprocess.run([str(BIN / "gg-data"), "grasps", str(cap), "--boxes", str(f), "--catalogue",
                          str(tmp_path / "bare.yaml"), "--out", str(tmp_path / "bare.npz")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    b = np.load(tmp_path / "bare.npz")
    assert np.array_equal(b["kind"], d["kind"]) and np.allclose(b["poses"], d["poses"])


def test_label_refuses_a_bad_catalogue_before_serving(tmp_path):
    p = _write(tmp_path, "  drill:\n    shape_class: hammer\n")
    res = subprocess.run([str(BIN / "gg-data"), "label", str(tmp_path), "--catalogue", str(p), "--port", "1"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and str(p) in res.stderr and "categories.drill.shape_class" in res.stderr


def test_dataset_records_the_catalogue_and_the_flag_wins(tmp_path):
    """`build-dataset --catalogue` wins over the pipeline's source.catalogue; the dataset records
    the catalogue (root attribute catalogue), `info` reports it and `validate` checks it."""
    import h5py

    from goalgrasp_data.dataset.reader import DatasetReader, validate_dataset

    pipe = tmp_path / "p.yaml"
    default = data_dir("pipelines") / "categories.yaml"
    pipe.write_text(f"schema_version: '1.0'\nname: mine\nseed: 2\nboxes: gt\n"
                    f"source: {{kind: synth, scenes: 2, catalogue: {default}}}\n"
                    "store: {quality: false, images: false}\n")
    out = tmp_path / "ds"
    cmd = [str(BIN / "gg-data"), "build-dataset", "--pipeline", str(pipe), "--out", str(out), "--quiet"]
    res = subprocess.run(cmd + ["--catalogue", str(MY_OBJECTS)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    mine = load_catalogue(MY_OBJECTS)
    r = DatasetReader(out)
    assert r.catalogue() == mine.record() and r.categories() == mine.names()
    assert str(tmp_path) not in r.root_attrs["pipeline"]           # the override is stored relative
    cats = {c for sid in r.scene_ids for c in r.scene(sid)[1]["gt_objects/category"].astype(str)}
    assert cats and cats <= set(mine.names())
    r.close()
    assert validate_dataset(out) == []
    info = subprocess.run([str(BIN / "gg-data"), "info", str(out), "--json"], capture_output=True, text=True)
    assert json.loads(info.stdout)["catalogue"]["sha256"] == mine.record()["sha256"]
    # a resume with the pipeline's own catalogue is another dataset: refused
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 2 and "other settings" in res.stderr
    # a record edited after the build is reported
    shard = sorted((out / "shards").glob("shard-*.h5"))[0]
    with h5py.File(shard, "a") as f:
        rec = json.loads(f.attrs["catalogue"])
        rec["shape_classes"]["orange"] = "box"
        f.attrs["catalogue"] = json.dumps(rec)
    problems = validate_dataset(out)
    assert any("root attribute catalogue" in p and shard.name in p for p in problems), problems
