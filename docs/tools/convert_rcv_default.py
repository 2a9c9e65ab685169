"""One-off: re-save the shipped RCV model (goalgrasp_data/models/rcv_default/) from pickled
ultralytics ``.pt`` checkpoints to tensors-only ``.npz`` (goalgrasp_data.rcv.weights), and check
that the converted model gives identical detections.

Run from the repository root, on a checkout whose rcv_default still holds the ``.pt`` files
(git history before the conversion), with the ``.pt`` files trusted (they are our own):

    python docs/tools/convert_rcv_default.py --scenes 8 --seed 4242

1. ``convert_model_folder`` writes the converted folder next to the original (this unpickles the
   ``.pt`` files; they are the project's own, trained by ``rcv train``).
2. On ``--scenes`` synthetic scenes (``--mix`` of all three types), ``detect_scene`` runs once with
   each view loaded the old way (``ultralytics.YOLO("view.pt")``) and once from the ``.npz``: every
   detection (class, confidence, front box, 3D box centre, size, rotation, levels, stop reason)
   and every raw YOLO output per view and image must be bit-identical.
3. ``--replace``: the ``.pt`` files are removed and the converted files put in their place.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from goalgrasp_data.rcv.detect import DEFAULT_MODEL, RCVModel, detect_scene  # noqa: E402
from goalgrasp_data.rcv.weights import convert_model_folder  # noqa: E402


class _LegacyModel(RCVModel):
    """The model folder loaded the old way: ``YOLO(view.pt)`` (unpickles; our own files)."""

    def __init__(self, npz_dir: Path, pt_dir: Path):
        super().__init__(npz_dir)
        self.pt_dir = pt_dir

    def _model(self, view):
        if view not in self._models:
            from goalgrasp_data.rcv.train import setup_ultralytics

            setup_ultralytics()
            from ultralytics import YOLO

            self._models[view] = YOLO(str(self.pt_dir / f"{view}.pt"))
        return self._models[view]


def _flat(dets) -> list[tuple]:
    out = []
    for d in dets:
        b = d.box_table
        out.append((d.category, d.confidence, tuple(np.asarray(d.front_box).ravel()), d.levels, d.stop, d.source,
                    None if b is None else (tuple(b.center), tuple(b.size), tuple(np.asarray(b.R).ravel())),
                    None if d.points_table is None else d.points_table.tobytes()))
    return out


def compare(npz_dir: Path, pt_dir: Path, n_scenes: int, seed: int) -> dict:
    from goalgrasp_data.grasp.sources import table_from_cam_of
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.synth.runner import run_synth

    new, old = RCVModel(npz_dir), _LegacyModel(npz_dir, pt_dir)
    raw_checked = 0
    with tempfile.TemporaryDirectory() as tmp:
        run_synth(Path(tmp) / "s", n_scenes, seed=seed, mix=(("single", 0.3), ("multi", 0.4), ("occluded", 0.3)),
                  progress=False)
        n_dets = 0
        for d in sorted((Path(tmp) / "s").glob("scene_*")):
            scene = read_capture(d)
            T = table_from_cam_of(scene)
            a, b = _flat(detect_scene(scene, new, T)), _flat(detect_scene(scene, old, T))
            if a != b:
                raise SystemExit(f"{d.name}: detections differ\n new {a}\n old {b}")
            n_dets += len(a)
            imgs = [scene.rgb, scene.rgb[::2, ::2].copy()]
            for v in ("front", "top", "side"):                 # raw YOLO outputs, low threshold
                for (xa, ca, fa), (xb, cb, fb) in zip(new.predict(v, imgs, 0.001), old.predict(v, imgs, 0.001),
                                                       strict=True):
                    if not (np.array_equal(xa, xb) and np.array_equal(ca, cb) and np.array_equal(fa, fb)):
                        raise SystemExit(f"{d.name}: raw {v} predictions differ")
                    raw_checked += len(fa)
            if new.has_classifier:
                boxes = np.array([[50, 40, 200, 220], [300, 200, 420, 330.0]])
                if not np.array_equal(new.classify(scene.rgb, boxes), old.classify(scene.rgb, boxes)):
                    raise SystemExit(f"{d.name}: crop classifier probabilities differ")
    return {"scenes": n_scenes, "detections": n_dets, "raw_boxes": raw_checked}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--replace", action="store_true", help="put the converted files in place of the .pt files")
    a = ap.parse_args()
    src = a.model
    out = src.with_name(src.name + ".converted")
    convert_model_folder(src, out)
    res = compare(out, src, a.scenes, a.seed)
    print(f"identical on {res['scenes']} scenes (seed {a.seed}): {res['detections']} detections, "
          f"{res['raw_boxes']} raw YOLO boxes")
    if a.replace:
        for p in src.glob("*.pt"):
            p.unlink()
        for p in out.iterdir():
            shutil.copyfile(p, src / p.name)
        shutil.rmtree(out)
        print(f"replaced {src}")


if __name__ == "__main__":
    main()
