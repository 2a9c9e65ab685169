"""What each pass after RCV's network stage buys today: every pass of mode 1's list
(``rcv.passes.AFTER_NETWORK``) and every network option (``rcv.passes.NETWORK_OPTIONS``) left out
in turn, against all of them, in one run.

Run: .venv/bin/python benchmarks/rcv_ablation.py --rcv-scenes DIR [DIR ...] [--grasp-scenes DIR ...]
     [--limit N] [--json out.json]

``--rcv-scenes``: held-out synthetic scene folders (``gg-data synth --seed 999`` / ``996``): mAP@0.25
and mAP@0.5 over all objects, as ``gg-data rcv eval`` scores them (the shipped model without a
catalogue, ``rcv.evaluate``). ``--grasp-scenes``: the ``eval-grasps`` seeds (``gg-data synth --seed
101`` / ``202`` / ``303``): top-5 M x beta over all objects, as ``gg-data eval-grasps --boxes rcv``
scores them (``grasp.evaluate.evaluate_scene``; the model takes the shipped catalogue's sizes).

The network stage runs once per scene and network variant (``rcv.detect.lift_scene``); each pass
ablation re-runs only the passes on its cached output (the passes return new detections, so the
cache is never edited). For the grasps, ``rcv.detect.detect_scene`` is replaced for the run by
that cached stage plus the passes without the one left out, and a scene whose boxes, classes and
points are the same as with every pass keeps the full run's grasp scores (the grasps are seeded
and depend on nothing else), so only the scenes a pass changes are scored again. Prints a table
(markdown) and, with ``--json``, writes every figure.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _signature(dets) -> str:
    """A digest of what the grasps read from detections: per position, class, confidence, box and points."""
    h = hashlib.sha256()
    for i, d in enumerate(dets):
        h.update(f"{i}|{d.category}|{d.confidence!r}|".encode())
        if d.box_table is not None:
            for a in (d.box_table.center, d.box_table.size, d.box_table.R, d.points_table):
                h.update(np.ascontiguousarray(a, np.float64).tobytes())
    return h.hexdigest()


def _rcv_scores(per_scene: dict) -> dict:
    """mAP@0.25 / @0.5 over all objects of ``per_scene`` {name: (gt records, detection records)}."""
    from goalgrasp_data.rcv.evaluate import _ap_for

    gts = {s: g for s, (g, _) in per_scene.items()}
    dts = {s: d for s, (_, d) in per_scene.items()}
    classes = sorted({r["category"] for g in gts.values() for r in g})
    every = lambda g: True  # noqa: E731
    out = {}
    for key, thr in (("mAP25", 0.25), ("mAP50", 0.5)):
        ap = _ap_for(gts, dts, classes, thr, every)
        out[key] = float(np.nanmean(list(ap.values()))) if ap else None
    return out


def _records(scene, dets):
    """(ground-truth records, detection records) of one scene as ``rcv.evaluate.scene_records``."""
    from goalgrasp_data.geometry.box3d import box_iou_3d, stack_boxes

    dets = [d for d in dets if d.box_table is not None]
    gts = scene.gt.objects
    iou = (box_iou_3d(stack_boxes([d.box_table for d in dets]), stack_boxes([o.box_table for o in gts]))
           if dets else np.zeros((0, len(gts))))
    recs = [{"category": o.category, "visible_fraction": float(o.visible_fraction)} for o in gts]
    return recs, [{"category": d.category, "confidence": d.confidence, "iou": iou[i].tolist()} for i, d in enumerate(dets)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rcv-scenes", nargs="*", type=Path, default=[])
    ap.add_argument("--grasp-scenes", nargs="*", type=Path, default=[])
    ap.add_argument("--limit", type=int, default=None, help="only the first N scenes of each folder")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import goalgrasp_data.rcv.detect as detect
    from goalgrasp_data.grasp.evaluate import aggregate, evaluate_scene
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.rcv.passes import AFTER_NETWORK, NETWORK_OPTIONS, Context, run_passes
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.synth.catalogue import load_catalogue

    def dirs(folders):
        return [p for f in folders for p in sorted(f.glob("scene_*"))[:args.limit]]

    variants = ["all"] + [n for n, _ in AFTER_NETWORK] + list(NETWORK_OPTIONS)
    net_of = {v: ((v,) if v in NETWORK_OPTIONS else ()) for v in variants}
    cache: dict = {}

    def stage(scene, model, T, net, where):
        key = (id(model), str(where), net)             # scene names repeat across folders
        if key not in cache:
            cache[key] = detect.lift_scene(scene, model, T, without=net)
        return cache[key]

    def dets_for(scene, model, T, v, where, extent=True):
        return run_passes(stage(scene, model, T, net_of[v], where), Context(scene, model, T, extent=extent),
                          AFTER_NETWORK, (v,) if v != "all" else ())

    res = {"variants": variants, "rcv": {}, "grasps": {}, "scenes": {}}
    t0 = time.perf_counter()
    rcv_dirs = dirs(args.rcv_scenes)
    if rcv_dirs:
        model = detect.RCVModel()
        per = {v: {} for v in variants}
        for d in rcv_dirs:
            scene = read_capture(d)
            T = scene.camera.table_from_cam
            for v in variants:
                per[v][f"{d.parent.name}/{d.name}"] = _records(scene, dets_for(scene, model, T, v, d))
        res["rcv"] = {v: _rcv_scores(per[v]) for v in variants}
        res["scenes"]["rcv"] = [f"{d.parent.name}/{d.name}" for d in rcv_dirs]
    g_dirs = dirs(args.grasp_scenes)
    if g_dirs:
        catalogue = load_catalogue()
        gripper, cfg = load_grasp_config(None)
        gmodel = detect.RCVModel()
        gmodel.use_catalogue(catalogue)
        real = detect.detect_scene
        current = {"v": "all", "dir": None}

        def patched(scene, model, T, conf=None, extent=True, **kw):
            assert conf is None and not kw, (conf, kw)
            return dets_for(scene, model, T, current["v"], current["dir"], extent)

        recs = {v: [] for v in variants}
        extras = {v: [] for v in variants}
        rescored = {v: 0 for v in variants}
        try:
            detect.detect_scene = patched
            for d in g_dirs:
                scene = read_capture(d)
                T = scene.camera.table_from_cam
                current["dir"] = d
                base = None
                for v in variants:
                    sig = _signature(dets_for(scene, gmodel, T, v, d))
                    if base is not None and sig == base[0]:
                        r, e = base[1], base[2]
                    else:
                        current["v"] = v
                        r, e = evaluate_scene(d, catalogue, gripper, cfg, "rcv", model=gmodel)
                        rescored[v] += 1
                        if base is None:
                            base = (sig, r, e)
                    recs[v] += r
                    extras[v].append(e)
        finally:
            detect.detect_scene = real
        res["grasps"] = {v: {"top5_m_beta": aggregate(recs[v], extras[v])["overall"]["top5_m_beta"],
                             "scenes_changed": rescored[v] if v != "all" else 0,
                             "grasp_errors": sum(e["grasp_error"] is not None for e in extras[v])} for v in variants}
        res["scenes"]["grasps"] = [f"{d.parent.name}/{d.name}" for d in g_dirs]
    res["seconds"] = round(time.perf_counter() - t0, 1)

    def f(x):
        return "–" if x is None else f"{x:.3f}"

    print("| left out | mAP@0.25 | mAP@0.5 | top-5 M×β | scenes changed (grasps) |\n|---|---|---|---|---|")
    for v in variants:
        r, g = res["rcv"].get(v, {}), res["grasps"].get(v, {})
        print(f"| {'nothing (all passes)' if v == 'all' else v} | {f(r.get('mAP25'))} | {f(r.get('mAP50'))} | "
              f"{f(g.get('top5_m_beta'))} | {g.get('scenes_changed', '–')} |")
    print(f"{len(rcv_dirs)} RCV scenes, {len(g_dirs)} grasp scenes, {res['seconds']} s")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
