"""Angle error of the table-plane estimate per camera pose and scene kind, on synthetic scenes.

For every camera pose of the synthetic renderer (``stand``, ``down``, ``rolled``, ``steep``) and
scene kind (``multi``, ``bin``) it renders ``--scenes`` scenes, fits the table plane from the
noisy depth alone (the capture's own ``table_from_cam`` hidden) and compares the plane normal
with the true one (degrees; an upside-down table is 180). A refused plane ("no table plane")
counts as a refusal, not an angle. ``--old PLANE_PY`` scores another ``plane.py`` (e.g. an
earlier version: ``git show REV:goalgrasp_data/geometry/plane.py > old_plane.py``) on the same
scenes, in the same run.

    PYTHONPATH=. python docs/tools/plane_accuracy.py --scenes 6 --old old_plane.py
"""

from __future__ import annotations

import argparse
import importlib.util
import json

import numpy as np

from goalgrasp_data.errors import GeometryError
from goalgrasp_data.geometry.plane import estimate_table_from_cam
from goalgrasp_data.geometry.pointcloud import backproject
from goalgrasp_data.synth.catalogue import load_catalogue
from goalgrasp_data.synth.compose import SynthConfig, make_scene

POSES = ("stand", "down", "rolled", "steep")
KINDS = ("multi", "bin")


def angle_deg(est: np.ndarray, true: np.ndarray) -> float:
    """Angle (degrees) between the table normals (table z in camera coordinates) of two
    ``table_from_cam`` (4, 4)."""
    return float(np.rad2deg(np.arccos(np.clip(est[2, :3] @ true[2, :3], -1.0, 1.0))))


def _load(path):
    spec = importlib.util.spec_from_file_location("old_plane", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.estimate_table_from_cam


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=6, help="scenes per pose and kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--old", default=None, help="another plane.py to score on the same scenes")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    a = ap.parse_args(argv)
    est = {"new": estimate_table_from_cam}
    if a.old:
        est = {"old": _load(a.old), **est}
    cat = load_catalogue()
    res = {}
    for pose in POSES:
        for kind in KINDS:
            cfg = SynthConfig(camera_pose=pose, mix=((kind, 1.0),))
            errs = {k: [] for k in est}
            refused = {k: 0 for k in est}
            for i in range(a.scenes):
                scene, _ = make_scene(cat, cfg, a.seed, i)
                pts, _ = backproject(scene.depth, scene.camera.K, stride=2)
                for k, f in est.items():
                    try:
                        errs[k].append(angle_deg(f(pts, np.random.default_rng(0)), scene.camera.table_from_cam))
                    except GeometryError:
                        refused[k] += 1
            for k in est:
                e = np.array(errs[k])
                res[f"{k} {pose} {kind}"] = {
                    "scenes": a.scenes, "refused": refused[k],
                    "median_deg": float(np.median(e)) if len(e) else None,
                    "max_deg": float(e.max()) if len(e) else None,
                    "over_2deg": int((e > 2.0).sum())}
                r = res[f"{k} {pose} {kind}"]
                med = "-" if r["median_deg"] is None else f"{r['median_deg']:.3f}"
                mx = "-" if r["max_deg"] is None else f"{r['max_deg']:.3f}"
                print(f"{k:<4} {pose:<7} {kind:<6} scenes {a.scenes:>3}  refused {r['refused']:>3}  "
                      f"median {med:>7}  max {mx:>7}  >2deg {r['over_2deg']:>3}", flush=True)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
