"""A user's own objects, end to end on small data (issue: "your own objects"): a catalogue of six
classes the synthetic one does not have (pipelines/examples/my_objects.yaml), captures brought in
through `gg-data import --from generic` (float-metre depth, a camK), the table fitted with
`gg-data plane --write`, two captures labelled in the labelling tool in Chromium (every object,
every level, its class picked from the catalogue), `rcv labels` / `rcv train --from` the shipped
model, `rcv detect` on a capture nobody labelled, and `build-dataset` from the captures with the
fine-tuned model's boxes, which `validate` accepts and which records the user's catalogue."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from browser import browser, chromium_path, draw_object, serve_app  # noqa: E402

from goalgrasp_data.geometry.transforms import invert_rigid  # noqa: E402
from goalgrasp_data.label.app import create_app  # noqa: E402
from goalgrasp_data.rcv.labels import LEVELS, labels_json_from_gt  # noqa: E402
from goalgrasp_data.resources import data_dir  # noqa: E402
from goalgrasp_data.scene.capture_io import read_capture  # noqa: E402
from goalgrasp_data.synth.catalogue import load_catalogue  # noqa: E402
from goalgrasp_data.synth.runner import run_synth  # noqa: E402

pytestmark = pytest.mark.slow
if chromium_path() is None:
    pytest.fail("Debian's chromium is needed for the browser tests: run `make system-deps` (as root) or "
                "`sudo apt-get install chromium`", pytrace=False)

MY_OBJECTS = data_dir("pipelines") / "examples" / "my_objects.yaml"
GG = [sys.executable, "-c", "import sys; from goalgrasp_data.cli import main; sys.exit(main())"]


def gg(*args, ok=True):
    p = subprocess.run([*GG, *map(str, args)], capture_output=True, text=True)
    if ok:
        assert p.returncode == 0, f"gg-data {' '.join(map(str, args))}\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
    return p


def truth_in_capture_frame(render: Path, capture: Path) -> dict:
    """What the labeller would save for the rendered objects, in the capture's own (fitted) table
    frame: the renderer's boxes moved from its table frame into the fitted one."""
    truth, cap = read_capture(render), read_capture(capture)
    M = cap.camera.table_from_cam @ invert_rigid(truth.camera.table_from_cam)
    objs = tuple(replace(o, box_table=o.box_table.transformed(M), table_from_obj=M @ o.table_from_obj)
                 for o in truth.gt.objects)
    return labels_json_from_gt(replace(cap, gt=replace(truth.gt, objects=objs)), np.random.default_rng(0))


def test_own_objects_from_import_to_a_validated_dataset(tmp_path):
    cat = load_catalogue(MY_OBJECTS)
    mine = cat.names()
    assert not set(mine) & set(load_catalogue().names()) and len(mine) >= 5
    render = tmp_path / "render"
    run_synth(render, 5, seed=3, mix=(("multi", 1.0),), catalogue_path=MY_OBJECTS, progress=False)
    renders = sorted(render.glob("scene_*"))
    caps = tmp_path / "captures"
    names = [f"desk_{i}" for i in range(len(renders))]
    for r, n in zip(renders, names, strict=True):           # as a camera SDK leaves them: no truth, no table
        raw = tmp_path / "raw" / n
        raw.mkdir(parents=True)
        s = read_capture(r)
        (raw / "rgb.png").write_bytes((r / "rgb.png").read_bytes())
        np.save(raw / "depth.npy", s.depth.astype(np.float32))
        np.save(raw / "camK.npy", s.camera.K)
        gg("import", raw / "rgb.png", "--from", "generic", "--depth", raw / "depth.npy", "--intrinsics",
           raw / "camK.npy", "--out", caps / n)
        assert not (caps / n / "gt.json").exists() and read_capture(caps / n).camera.table_from_cam is None
        gg("plane", caps / n, "--write")
        assert read_capture(caps / n).camera.table_from_cam is not None

    # label the first two captures in the browser: every object, every level, its catalogue class
    want = {n: truth_in_capture_frame(r, caps / n) for r, n in zip(renders[:2], names[:2], strict=True)}
    classes_seen = set()
    app = create_app(caps, classes=mine)                    # what `gg-data label --catalogue` serves
    with browser(tmp_path / "chromium") as ctx, serve_app(app) as url:
        page = ctx.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        for n in names[:2]:
            page.goto(f"{url}/#{n}")
            page.wait_for_function(f"window.gg && window.gg.ready && gg.state().cid === '{n}' && gg.doc() !== null")
            for o in want[n]["objects"]:
                page.keyboard.press("Escape")               # nothing selected: the key sets the next box's class
                page.keyboard.press(str(mine.index(o["category"]) + 1))
                draw_object(page, o, LEVELS)
                classes_seen.add(o["category"])
            page.keyboard.press("r")                        # reviewed: done
            page.evaluate("gg.idle()")
        assert errors == []
        page.close()
    for n in names[:2]:
        doc = json.loads((caps / n / "labels.json").read_text())
        assert doc["reviewed"] and [o["category"] for o in doc["objects"]] == [o["category"] for o in want[n]["objects"]]
        assert all(len(o["levels"]) == LEVELS for o in doc["objects"])
    # the third as the labeller saves it too (written here), the last two nobody labelled
    (caps / names[2] / "labels.json").write_text(json.dumps({**truth_in_capture_frame(renders[2], caps / names[2]),
                                                              "reviewed": True}))
    classes_seen |= {o["category"] for o in json.loads((caps / names[2] / "labels.json").read_text())["objects"]}
    assert len(classes_seen) >= 4, classes_seen

    # train on them, fine-tuned from the shipped model, with the user's catalogue
    gg("rcv", "labels", caps, "--catalogue", MY_OBJECTS, "--out", tmp_path / "labels")
    gg("rcv", "train", tmp_path / "labels", "--from", "shipped", "--catalogue", MY_OBJECTS, "--epochs", 1,
       "--imgsz", 64, "--batch", 4, "--out", tmp_path / "model")
    m = json.loads((tmp_path / "model" / "manifest.json").read_text())
    assert m["classes"] == mine and m["catalogue"] == cat.record() and m["from"]
    # detection on a capture nobody labelled: classes of the catalogue only; the synthetic
    # catalogue is refused for this model
    held = caps / names[-1]
    gg("rcv", "detect", held, "--model", tmp_path / "model", "--catalogue", MY_OBJECTS, "--out", tmp_path / "boxes.json")
    boxes = json.loads((tmp_path / "boxes.json").read_text())
    from goalgrasp_data.synth.catalogue import unknown_category

    cats = {o["category"] for o in boxes["objects"]}       # the catalogue's classes, or a box fitted to
    assert {c for c in cats if unknown_category(c) is None} <= set(mine)   # points no class explains
    assert all(unknown_category(c) is not None for c in cats - set(mine)), cats
    bad = gg("rcv", "detect", held, "--model", tmp_path / "model", "--out", tmp_path / "b2.json", ok=False)
    assert bad.returncode == 2 and "catalogue" in bad.stderr and not (tmp_path / "b2.json").exists()
    # and a dataset of every capture with the fine-tuned model's boxes
    pipe = {"schema_version": "1.0", "name": "mine", "seed": 0,
            "source": {"kind": "captures", "path": str(caps), "catalogue": str(MY_OBJECTS)},
            "boxes": "rcv", "model": str(tmp_path / "model"), "store": {"shard_mb": 50}}
    (tmp_path / "mine.yaml").write_text(yaml.safe_dump(pipe))
    gg("build-dataset", "--pipeline", tmp_path / "mine.yaml", "--out", tmp_path / "ds", "--quiet")
    v = gg("validate", tmp_path / "ds", "--json")
    assert json.loads(v.stdout)["valid"] is True
    info = json.loads(gg("info", tmp_path / "ds", "--json").stdout)
    assert info["catalogue"]["sha256"] == cat.record()["sha256"] and info["scenes"]["done"] == len(names)
