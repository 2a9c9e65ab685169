"""The path of docs/your_own_objects.md, run end to end on captures our renderer makes in place
of a camera (no real captures ship with the project), each written in the generic layout a
camera SDK leaves behind (colour PNG, float32 depth in metres as .npy, a 3x3 camK .npy).

Every step is the `gg-data` command the document gives; each is printed before it runs, with
what it printed. The one step a person does in the browser (`gg-data label`) is stood in for by
writing each training capture's `labels.json` from the renderer's truth, as the labeller would
save it (the same schema, every recursion level, marked reviewed). The renderer's truth is
used for nothing else: the table plane, the boxes and the grasps all come from the commands.

    PYTHONPATH=. python docs/tools/own_objects_walkthrough.py --out own_run [--captures 24] [--epochs 10]
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

CATALOGUE = "pipelines/examples/my_objects.yaml"


def run(args: list[str], log: list, check: bool = True) -> str:
    """Run one gg-data command, print it and the tail of its output; returns stdout."""
    cmd = ["gg-data", *args]
    print("$ " + " ".join(shlex.quote(a) for a in cmd), flush=True)
    t0 = time.time()
    p = subprocess.run([sys.executable, "-c", "import sys; from goalgrasp_data.cli import main; sys.exit(main())", *args],
                       capture_output=True, text=True)
    dt = time.time() - t0
    out = (p.stdout + p.stderr).strip()
    tail = "\n".join(out.splitlines()[-12:])
    print(tail + f"\n  [{dt:.1f} s, exit {p.returncode}]\n", flush=True)
    log.append({"cmd": " ".join(cmd), "rc": p.returncode, "s": round(dt, 1), "out": tail})
    if check and p.returncode != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}")
    return p.stdout


def as_generic(capture: Path, out: Path) -> None:
    """A capture folder of ours as a camera SDK would leave it: rgb.png, depth.npy (float32
    metres, 0 = no reading), camK.npy (3x3 pixels). Nothing else (no table, no truth)."""
    from goalgrasp_data.scene.capture_io import read_capture

    s = read_capture(capture)
    out.mkdir(parents=True, exist_ok=True)
    (out / "rgb.png").write_bytes((capture / "rgb.png").read_bytes())
    np.save(out / "depth.npy", s.depth.astype(np.float32))
    np.save(out / "camK.npy", np.asarray(s.camera.K, float))


def labels_as_drawn(render: Path, capture: Path, seed: int) -> None:
    """Write ``capture/labels.json`` as the labeller would save it for the objects the renderer
    placed: their boxes moved from the renderer's table frame into the one the capture now has
    (fitted by `gg-data plane --write`), every level's cross views from the capture's own points."""
    from goalgrasp_data.geometry.transforms import invert_rigid
    from goalgrasp_data.rcv.labels import labels_json_from_gt
    from goalgrasp_data.scene.capture_io import read_capture

    truth, cap = read_capture(render), read_capture(capture)
    M = cap.camera.table_from_cam @ invert_rigid(truth.camera.table_from_cam)        # fitted <- rendered table
    objs = tuple(replace(o, box_table=o.box_table.transformed(M), table_from_obj=M @ o.table_from_obj)
                 for o in truth.gt.objects)
    doc = labels_json_from_gt(replace(cap, gt=replace(truth.gt, objects=objs)), np.random.default_rng(seed))
    doc["reviewed"] = True
    (capture / "labels.json").write_text(json.dumps(doc, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--captures", type=int, default=24, help="captures made (the last 4 are not labelled)")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=5)
    a = ap.parse_args()
    W, log = a.out, []
    W.mkdir(parents=True, exist_ok=True)
    # 0. the captures: rendered, then written as a camera SDK would (no truth, no table)
    run(["synth", "--out", str(W / "render"), "--scenes", str(a.captures), "--seed", str(a.seed),
         "--catalogue", CATALOGUE, "--mix", "single=0.2,multi=0.8", "--camera", "any", "--quiet"], log)
    renders = sorted((W / "render").glob("scene_*"))
    names = [f"desk_{i:02d}" for i in range(len(renders))]
    for r, n in zip(renders, names, strict=True):
        as_generic(r, W / "raw" / n)
    # 1. import each into our capture layout
    for n in names:
        raw = W / "raw" / n
        run(["import", str(raw / "rgb.png"), "--from", "generic", "--depth", str(raw / "depth.npy"),
             "--intrinsics", str(raw / "camK.npy"), "--out", str(W / "captures" / n)], log)
    # 2. the table plane of each, looked at once and written into the capture
    run(["plane", str(W / "captures" / names[0]), "--out", str(W / "plane.png")], log)
    for n in names:
        run(["plane", str(W / "captures" / n), "--write"], log)
    # 3. label (in the browser: gg-data label captures --catalogue ...); stood in for here
    train = names[:-4]
    for r, n in zip(renders, names, strict=True):
        if n in train:
            labels_as_drawn(r, W / "captures" / n, a.seed)
    # 4. train on the labels, fine-tuned from the shipped model
    run(["rcv", "labels", str(W / "captures"), "--catalogue", CATALOGUE, "--out", str(W / "labels")], log)
    run(["rcv", "train", str(W / "labels"), "--from", "shipped", "--catalogue", CATALOGUE,
         "--epochs", str(a.epochs), "--out", str(W / "model")], log)
    # 5. detect on a capture nobody labelled, then grasps on its boxes
    held = W / "captures" / names[-1]
    run(["rcv", "detect", str(held), "--model", str(W / "model"), "--catalogue", CATALOGUE,
         "--out", str(W / "boxes.json")], log)
    run(["grasps", str(held), "--boxes", str(W / "boxes.json"), "--catalogue", CATALOGUE,
         "--out", str(W / "grasps.npz")], log)
    # 6. the dataset of every capture, boxes from the model
    pipe = {"schema_version": "1.0", "name": "my_objects", "seed": 0,
            "source": {"kind": "captures", "path": str((W / "captures").resolve()),
                       "catalogue": str(Path(CATALOGUE).resolve())},
            "boxes": "rcv", "model": str((W / "model").resolve())}
    import yaml

    (W / "my_objects.yaml").write_text(yaml.safe_dump(pipe, sort_keys=False))
    run(["build-dataset", "--pipeline", str(W / "my_objects.yaml"), "--out", str(W / "dataset"), "--quiet"], log)
    run(["validate", str(W / "dataset")], log)
    run(["info", str(W / "dataset")], log)
    run(["review", str(W / "dataset"), "--out", str(W / "dataset.rrd"), "--quiet"], log)
    (W / "walkthrough.json").write_text(json.dumps(log, indent=1))


if __name__ == "__main__":
    main()
