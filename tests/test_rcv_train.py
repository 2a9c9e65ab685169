"""Training on a user's own labels: `rcv labels` on any captures folder, --catalogue on labels and
train, a validation split that is never empty, `rcv train --from MODEL` fine-tuning, and
ultralytics' run folders kept inside the model's own folder (real YOLO training, tiny sizes)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.rcv.labels import FEW_CAPTURES, split_captures
from goalgrasp_data.synth.catalogue import load_catalogue
from goalgrasp_data.synth.runner import run_synth

REPO = Path(__file__).resolve().parents[1]
MY_OBJECTS = REPO / "tests" / "data" / "my_objects.yaml"
TINY = ["--epochs", "1", "--imgsz", "64", "--batch", "8"]


@pytest.fixture(scope="module")
def my_scenes(tmp_path_factory):
    """Three synthetic captures of the five objects of tests/data/my_objects.yaml."""
    d = tmp_path_factory.mktemp("my_scenes")
    run_synth(d, 3, seed=1503, mix=(("multi", 1.0),), catalogue_path=MY_OBJECTS, progress=False)
    return d


def _captures(src: Path, dst: Path, names: dict[str, str]) -> Path:
    """Copy scenes of ``src`` into ``dst`` under other names ({scene: new name})."""
    dst.mkdir(parents=True)
    for s, n in names.items():
        shutil.copytree(src / s, dst / n)
    return dst


def _files(root: Path) -> dict[str, float]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_labels_reads_any_capture_names_and_skips_unlabelled(my_scenes, tmp_path):
    """Captures named anything (not scene_*), one labelled in the tool (labels.json, no gt),
    one synthetic (gt.json), one unlabelled: the label set holds the two labelled ones and the
    command notes the skipped one; the manifest records the catalogue."""
    from goalgrasp_data.rcv.labels import labels_json_from_gt
    from goalgrasp_data.scene.capture_io import read_capture

    caps = _captures(my_scenes, tmp_path / "caps", {"scene_000000": "kitchen_a", "scene_000001": "bench-2",
                                                    "scene_000002": "nolabels"})
    doc = labels_json_from_gt(read_capture(caps / "kitchen_a"), np.random.default_rng(0))
    (caps / "kitchen_a" / "labels.json").write_text(json.dumps(doc))
    (caps / "kitchen_a" / "gt.json").unlink()
    (caps / "nolabels" / "gt.json").unlink()
    (caps / "notes").mkdir()                                     # not a capture: no camera.json
    res = CliRunner().invoke(main, ["rcv", "labels", str(caps), "--out", str(tmp_path / "labels"),
                                    "--catalogue", str(MY_OBJECTS)])
    assert res.exit_code == 0, res.output
    assert "skipped 1 capture(s) without labels.json or gt.json: nolabels" in res.output
    assert "only 2 labelled captures: 1 for training, 1 for validation" in res.output
    man = json.loads((tmp_path / "labels" / "labels.json").read_text())
    cat = load_catalogue(MY_OBJECTS)
    assert man["classes"] == cat.names() and man["catalogue"] == cat.record()
    assert man["scenes"] == 2 and man["unlabelled"] == 1 and man["splits"] == {"train": 1, "val": 1}
    fronts = sorted(p.stem for p in (tmp_path / "labels" / "front" / "labels").rglob("*.txt"))
    assert fronts == ["bench-2", "kitchen_a"]
    n = len(doc["objects"])
    lines = [x for x in next((tmp_path / "labels" / "front" / "labels").rglob("kitchen_a.txt")).read_text().split("\n") if x]
    assert len(lines) == n and {int(x.split()[0]) for x in lines} <= set(range(len(cat.names())))


def test_labels_errors_name_the_folder_capture_object_and_catalogue(my_scenes, tmp_path):
    runner = CliRunner()

    def run(folder, *extra):
        return runner.invoke(main, ["rcv", "labels", str(folder), "--out", str(tmp_path / "out"), *extra])

    (tmp_path / "empty").mkdir()
    r = run(tmp_path / "empty")
    assert r.exit_code == 2 and f"{tmp_path / 'empty'}: no capture folders" in r.output
    r = run(my_scenes / "scene_000000")                          # a capture, not a folder of captures
    assert r.exit_code == 2 and "it is itself a capture" in r.output
    caps = _captures(my_scenes, tmp_path / "unl", {"scene_000000": "a", "scene_000001": "b"})
    for c in ("a", "b"):
        (caps / c / "gt.json").unlink()
    r = run(caps)
    assert r.exit_code == 2 and "none of its 2 captures is labelled" in r.output and "gg-data label" in r.output
    one = _captures(my_scenes, tmp_path / "one", {"scene_000000": "only"})
    r = run(one, "--catalogue", str(MY_OBJECTS))
    assert r.exit_code == 2 and "1 labelled capture(s): training needs at least 2" in r.output
    # the synthetic catalogue (the default) has no mustard_bottle, tuna_can ...
    caps = _captures(my_scenes, tmp_path / "two", {"scene_000000": "a", "scene_000001": "b"})
    r = run(caps)
    assert r.exit_code == 2, r.output
    gt = json.loads((caps / "a" / "gt.json").read_text())["objects"][0]
    assert f"{caps / 'a' / 'gt.json'}: object {gt['id']} has category {gt['category']!r}" in r.output
    assert "pipelines/categories.yaml" in r.output and "--catalogue" in r.output
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.partial-*"))
    # and a labels.json object of a class the catalogue lacks
    doc = {"schema_version": "1.1.0", "image": "rgb.png", "reviewed": True,
           "objects": [{"id": 7, "category": "drill", "source": "human", "front": [10, 10, 60, 60], "levels": []}]}
    (caps / "b" / "labels.json").write_text(json.dumps(doc))
    r = run(caps, "--catalogue", str(MY_OBJECTS))
    assert r.exit_code == 2 and f"{caps / 'b' / 'labels.json'}: object 7 has category 'drill'" in r.output
    assert str(MY_OBJECTS) in r.output


def test_the_split_is_never_empty():
    for n in range(2, 14):
        for seed in range(6):
            for vf in (0.0, 0.2, 0.5, 0.99):
                split, warn = split_captures(n, seed, vf)
                assert "train" in split and "val" in split, (n, seed, vf)
                assert bool(warn) == (n < FEW_CAPTURES)
                if warn:
                    assert f"only {n} labelled captures" in warn[0] and f"{split.count('val')} for validation" in warn[0]
    # the draw alone would have left val empty here: one capture is moved there
    assert all(np.random.default_rng([0, i]).random() >= 0.2 for i in range(2))
    assert split_captures(2, 0, 0.2)[0].count("val") == 1
    from goalgrasp_data.errors import ConfigError

    with pytest.raises(ConfigError, match="at least 2"):
        split_captures(1, 0, 0.2)
    with pytest.raises(ConfigError, match="val-fraction"):
        split_captures(5, 0, 1.0)


def test_two_captures_train_with_a_relative_out_and_write_only_there(my_scenes, tmp_path):
    """Two captures (seed 0 would have drawn both into train, which ultralytics cannot validate),
    `rcv labels` and `rcv train` with relative paths from a working folder, and a settings file
    whose runs_dir points into another checkout (as the first checkout to run ultralytics left
    it): the model is written, and nothing lands outside the labels and the model folder."""
    caps = _captures(my_scenes, tmp_path / "work" / "caps", {"scene_000000": "a", "scene_000001": "b"})
    cache = tmp_path / "cache"
    other = tmp_path / "other_checkout"
    (other / "runs").mkdir(parents=True)
    settings = cache / "ultralytics" / "Ultralytics" / "settings.json"
    settings.parent.mkdir(parents=True)
    settings.write_text(json.dumps({"settings_version": "0.0.8", "runs_dir": str(other / "runs"),
                                    "weights_dir": str(other / "weights"), "datasets_dir": str(other / "datasets"),
                                    "sync": False}))
    env = {**os.environ, "GG_DATA_CACHE": str(cache), "PYTHONPATH": str(REPO)}
    gg = [sys.executable, "-c", "import sys; from goalgrasp_data.cli import main; sys.argv[0] = 'gg-data'; main()"]
    work = caps.parent
    r = subprocess.run([*gg, "rcv", "labels", "caps", "--out", "labels", "--catalogue", str(MY_OBJECTS)],
                       cwd=work, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "1 train / 1 val" in r.stdout and "only 2 labelled captures" in r.stderr
    before = _files(tmp_path)
    r = subprocess.run([*gg, "rcv", "train", "labels", "--out", "model", "--catalogue", str(MY_OBJECTS), *TINY],
                       cwd=work, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    after = _files(tmp_path)
    changed = {p for p in after if before.get(p) != after[p]} | (set(before) - set(after))
    # besides the model: ultralytics' settings and fonts in the cache; nothing else, nowhere
    # else (its label index, ``*.cache``, is written in the model's temporary folder)
    outside = {p for p in changed if not p.startswith("work/model/")}
    assert outside <= {f"cache/ultralytics/Ultralytics/{n}" for n in ("settings.json", "Arial.ttf", "Arial.Unicode.ttf")}, \
        sorted(outside)
    assert any(p.startswith("work/model/") for p in changed)
    assert not any((other / "runs").iterdir()) and sorted(p.name for p in other.iterdir()) == ["runs"]
    assert not list(work.glob(".model.partial-*"))
    from goalgrasp_data.outputs import MARKER    # the output marker (README "Conventions")

    assert sorted(p.name for p in (work / "model").iterdir() if p.name != MARKER) == [
        "classify.npz", "front.npz", "manifest.json", "side.npz", "top.npz"]
    s = json.loads(settings.read_text())
    for k in ("runs_dir", "weights_dir", "datasets_dir"):
        assert Path(s[k]).is_relative_to(cache) and not Path(s[k]).is_relative_to(other), (k, s[k])
    m = json.loads((work / "model" / "manifest.json").read_text())
    assert m["classes"] == load_catalogue(MY_OBJECTS).names() and "from" not in m
    assert m["catalogue"] == load_catalogue(MY_OBJECTS).record()


def test_fine_tune_from_the_shipped_model_on_new_classes(my_scenes, tmp_path):
    """`rcv train --from shipped` on five new classes: every tensor but the class heads comes from
    the shipped model, and the manifest records the model it started from and the catalogue."""
    runner = CliRunner()
    labels, model = tmp_path / "labels", tmp_path / "model"
    r = runner.invoke(main, ["rcv", "labels", str(my_scenes), "--out", str(labels), "--catalogue", str(MY_OBJECTS)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["rcv", "train", str(labels), "--out", str(model), "--from", "shipped",
                             "--catalogue", str(MY_OBJECTS), *TINY])
    assert r.exit_code == 0, r.output
    m = json.loads((model / "manifest.json").read_text())
    shipped = json.loads((REPO / "goalgrasp_data" / "models" / "rcv_default" / "manifest.json").read_text())
    cat = load_catalogue(MY_OBJECTS)
    assert m["classes"] == cat.names() and m["catalogue"] == cat.record()
    f = m["from"]
    assert f["model"].startswith("goalgrasp_data/models/rcv_default") and f["data_sha256"] == shipped["data_sha256"]
    assert f["weights_sha256"] == {v: e["sha256"] for v, e in shipped["weights"].items()}
    assert f["scratch"] == [] and set(f["views"]) == {"front", "top", "side", "classify"}
    # the class heads (cv3.*.2 of the detectors, the classifier's linear layer) are the only fresh tensors
    assert {v: e["tensors_fresh"] for v, e in f["views"].items()} == {"front": 6, "top": 6, "side": 6, "classify": 2}
    assert all(e["tensors_loaded"] > 100 for e in f["views"].values())
    from goalgrasp_data.rcv.detect import RCVModel

    assert RCVModel(model).classes == cat.names()
    # --from a fine-tuned model: all its tensors fit (same classes)
    r = runner.invoke(main, ["rcv", "train", str(labels), "--out", str(tmp_path / "m2"), "--from", str(model),
                             "--catalogue", str(MY_OBJECTS), *TINY])
    assert r.exit_code == 0, r.output
    f2 = json.loads((tmp_path / "m2" / "manifest.json").read_text())["from"]
    assert f2["model"] == str(model) and f2["catalogue_sha256"] == cat.record()["sha256"]
    assert all(e["tensors_fresh"] == 0 for e in f2["views"].values())


def test_load_matching_keeps_the_backbone_and_refreshes_the_head():
    """The tensors of the shipped front detector (15 classes) in a 5-class network: backbone and
    neck equal the shipped ones, the class head keeps its fresh initialisation."""
    from goalgrasp_data.rcv.detect import DEFAULT_MODEL
    from goalgrasp_data.rcv.train import load_matching
    from goalgrasp_data.rcv.weights import bundled_yaml, read_arrays
    from goalgrasp_data.rcv.yolo_env import setup_ultralytics

    setup_ultralytics()
    import tempfile

    from ultralytics import YOLO

    meta = json.loads((DEFAULT_MODEL / "manifest.json").read_text())["weights"]["front"]
    arrays = read_arrays(DEFAULT_MODEL / meta["file"], meta["sha256"])
    with tempfile.TemporaryDirectory() as tmp:
        net = YOLO(str(bundled_yaml("yolov8n.yaml", 5, Path(tmp)))).model
    fresh_before = {k: v.clone() for k, v in net.state_dict().items()}
    rep = load_matching(net, arrays)
    state = net.state_dict()
    assert sorted(rep["fresh"]) == sorted(f"model.22.cv3.{i}.2.{p}" for i in range(3) for p in ("weight", "bias"))
    assert rep["loaded"] == len(state) - 6
    k = "model.0.conv.weight"
    assert np.array_equal(state[k].numpy(), arrays[k].astype(np.float32))
    assert all(np.array_equal(state[k].numpy(), fresh_before[k].numpy()) for k in rep["fresh"])


def test_train_errors(my_scenes, tmp_path):
    runner = CliRunner()
    labels = tmp_path / "labels"
    r = runner.invoke(main, ["rcv", "labels", str(my_scenes), "--out", str(labels), "--catalogue", str(MY_OBJECTS)])
    assert r.exit_code == 0, r.output
    # trained without the catalogue it was written with
    r = runner.invoke(main, ["rcv", "train", str(labels), "--out", str(tmp_path / "m"), *TINY])
    assert r.exit_code == 2 and "the label set was written for the classes" in r.output
    assert "categories.yaml" in r.output and "--catalogue" in r.output
    r = runner.invoke(main, ["rcv", "train", str(labels), "--out", str(tmp_path / "m"), "--catalogue", str(MY_OBJECTS),
                             "--from", str(tmp_path / "nowhere"), *TINY])
    assert r.exit_code == 2 and "--from" in r.output and "no such model folder" in r.output
    (tmp_path / "notamodel").mkdir()
    r = runner.invoke(main, ["rcv", "train", str(labels), "--out", str(tmp_path / "m"), "--catalogue", str(MY_OBJECTS),
                             "--from", str(tmp_path / "notamodel"), *TINY])
    assert r.exit_code == 2 and "not an RCV model folder" in r.output
    assert not (tmp_path / "m").exists() and not list(tmp_path.glob(".m.partial-*"))


# ------------------------------------------------------------------------------------------------
# what ultralytics is handed: a data.yaml of ours and links, never the label set's own files

def _label_set(my_scenes, dst: Path) -> Path:
    r = CliRunner().invoke(main, ["rcv", "labels", str(my_scenes), "--out", str(dst), "--catalogue", str(MY_OBJECTS)])
    assert r.exit_code == 0, r.output
    return dst


class _Marker:
    """Pickles to ``open(path, "w")``: unpickling it creates the file (code from a file ran)."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.fixture(scope="module")
def label_set(my_scenes, tmp_path_factory):
    return _label_set(my_scenes, tmp_path_factory.mktemp("ls") / "labels3")


def test_a_download_string_in_data_yaml_never_runs(label_set, tmp_path):
    """ultralytics executes a data.yaml's `download:` as Python when `val` is missing; `rcv
    train` handed it the label set's own data.yaml, so a label set someone sent ran its code."""
    evil = tmp_path / "evil"
    shutil.copytree(label_set, evil)
    marker = tmp_path / "MARKER"
    y = evil / "front" / "data.yaml"
    y.write_text(y.read_text().replace("val: images/val", "val: images/missing")
                 + f"download: \"open({str(marker)!r}, 'w').write('ran')\"\n")
    r = CliRunner().invoke(main, ["rcv", "train", str(evil), "--out", str(tmp_path / "m"), "--catalogue",
                                  str(MY_OBJECTS), *TINY])
    assert not marker.exists(), "the label set's download: string ran"
    assert r.exit_code == 2 and f"{y}: key(s) download are not read by gg-data" in r.output, r.output
    assert not (tmp_path / "m").exists() and not list(tmp_path.glob(".m.partial-*"))
    # without the download key, a val folder outside the label set is refused too
    y.write_text(y.read_text().split("download:")[0].replace("val: images/missing", f"val: {tmp_path}"))
    r = CliRunner().invoke(main, ["rcv", "train", str(evil), "--out", str(tmp_path / "m"), "--catalogue",
                                  str(MY_OBJECTS), *TINY])
    assert r.exit_code == 2 and f"val: {tmp_path}: resolves to {tmp_path}, outside the label set" in r.output, r.output


def test_a_copied_label_set_trains_on_the_copy_and_is_never_written(label_set, tmp_path):
    """`cp -r labels3 moved && rcv train moved` read labels3 (data.yaml's absolute path:) and
    wrote ultralytics' *.cache files into it: a copy, its original deleted, trains; nothing in
    the copy changes; a pickled *.cache planted in it (ultralytics unpickles its label index)
    is never read."""
    orig = tmp_path / "labels3"
    shutil.copytree(label_set, orig)
    moved = tmp_path / "moved"
    shutil.copytree(orig, moved)
    shutil.rmtree(orig)
    marker = tmp_path / "MARKER"
    for rel in ("front/labels/train.cache", "front/labels/val.cache", "top/labels/train.cache",
                "classify/train.cache"):
        with open(moved / rel, "wb") as f:
            np.save(f, np.array(_Marker(marker), dtype=object), allow_pickle=True)
    before = _files(moved)
    from goalgrasp_data.rcv.train import train_rcv

    m = train_rcv(moved, tmp_path / "m", epochs=1, imgsz=64, batch=8, views=("front", "classify"),
                  catalogue=load_catalogue(MY_OBJECTS), catalogue_file=MY_OBJECTS)
    assert not marker.exists(), "a *.cache planted in the label set was unpickled"
    assert _files(moved) == before and not orig.exists()
    assert m["views"] == ["front", "classify"] and {"front.npz", "classify.npz"} <= {
        p.name for p in (tmp_path / "m").iterdir()}


def test_links_out_of_the_label_set_are_refused(label_set, tmp_path):
    from goalgrasp_data.rcv.yolo_env import training_data

    ls = tmp_path / "ls"
    shutil.copytree(label_set, ls)
    img = next((ls / "side" / "images" / "train").iterdir())
    img.unlink()
    img.symlink_to(REPO / "goalgrasp_data" / "models" / "rcv_default" / "manifest.json")
    classes = load_catalogue(MY_OBJECTS).names()
    with pytest.raises(Exception, match=f"{img}: a link or special file in the label set"):
        training_data(ls, "side", classes, tmp_path / "d1")
    d = training_data(ls, "front", classes, tmp_path / "d2")
    import yaml

    assert list(yaml.safe_load(d.read_text())) == ["path", "train", "val", "names"]
    assert all(p.is_symlink() and p.resolve().is_relative_to(ls) for p in (d.parent / "images").rglob("*.png"))
