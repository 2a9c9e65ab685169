"""Benchmark of grasp generation: candidates generated, filtered (Eq. 2-5) and scored (Eq. 6)
per second on one core, the time per object for about 1000 candidates, and a 4-object scene.

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_grasps.py [--json out.json]
     [--previous DIR]   # DIR: a checkout of the code to compare with (git worktree add DIR REV)

Reference in the same run: the same box pipeline (Alg. 1 + Eq. 2-6) written as a plain Python
loop over grasps, the way a direct transcription of the paper's pseudo-code would run. The
ratio shows what vectorisation buys; the goal is under 10 ms per object for ~1000 candidates.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# GG_BENCH_CODE: the checkout whose goalgrasp_data is measured (``--previous`` runs this script on
# another checkout's code in a subprocess, with the same scene)
sys.path.insert(0, os.environ.get("GG_BENCH_CODE", str(Path(__file__).resolve().parents[1])))

import numpy as np  # noqa: E402


def loop_reference(size, box_cam_center, gravity, others, gripper, cfg, rng):
    """Alg. 1 + Eq. 2-6, one grasp at a time (box frame = cam frame here, identity pose)."""
    from goalgrasp_data.grasp.generators import ST0

    h = np.asarray(size) / 2
    half_diag = float(np.linalg.norm(size)) / 2
    out = []
    for face, side, line in ST0:
        other = 3 - face - line
        for _ in range(cfg.samples):
            p = np.zeros(3)
            p[face] = side * h[face]
            p[line] = rng.uniform(-1, 1) * h[line]
            X = np.zeros(3)
            X[face] = -side
            Y = np.zeros(3)
            Y[other] = 1.0
            for tilt in (0.0, rng.uniform(-cfg.tilt_rad, cfg.tilt_rad)):
                c, s = np.cos(tilt), np.sin(tilt)
                Z = np.cross(X, Y)
                Xt = c * X - s * Z
                Zt = np.cross(Xt, Y)
                w = float(np.abs(Y) @ size)
                bits = 0
                if 1 - Xt @ gravity >= cfg.th0:
                    bits |= 1
                if p[2] + h[2] <= min(cfg.th1_m, h[2]):       # height above the box bottom
                    bits |= 2
                if w >= gripper.w_max_m:
                    bits |= 4
                for oc, osz in others:
                    q = np.maximum(np.abs(p - oc) - osz / 2, 0)
                    if np.linalg.norm(q) <= cfg.th2_m:
                        bits |= 8
                d1 = abs((box_cam_center - p) @ Zt)
                d2 = np.linalg.norm(p - box_cam_center)
                M = 0.5 * (1 - d1 / half_diag) + 0.5 * (1 - d2 / half_diag)
                out.append((Xt, Y, Zt, p, w, bits, M))
    return out


def observed_figures(scene_dir, cat, gripper, reps):
    """The path ``eval-grasps`` / ``dataset build`` run on a synthetic multi-object scene (visible
    boxes, default config): ``scene_grasps`` without the observation (the previous code) and with
    it (refinement + observed collision, empty and unseen checks, plus building the observation
    from the depth image), in the same run; ms per object."""
    import tempfile

    from goalgrasp_data.grasp import scene_grasps
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.grasp.observed import observation_from_scene
    from goalgrasp_data.grasp.sources import objects_from_scene
    from goalgrasp_data.scene.capture_io import read_capture

    _, cfg = load_grasp_config()
    with tempfile.TemporaryDirectory() as tmp:
        if scene_dir is None:
            from goalgrasp_data.synth.runner import run_synth

            run_synth(Path(tmp), 1, seed=101, mix=(("multi", 1.0),), progress=False)
            scene_dir = sorted(Path(tmp).glob("scene_*"))[0]
        scene = read_capture(scene_dir)
    objs, T, _ = objects_from_scene(scene, "visible")

    def best(fn):
        fn()
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            r = fn()
            ts.append(time.perf_counter() - t0)
        return min(ts), r

    t_old, r_old = best(lambda: scene_grasps(objs, T, cat, gripper, cfg, seed=0))
    t_new, r_new = best(lambda: scene_grasps(objs, T, cat, gripper, cfg, seed=0,
                                             observation=observation_from_scene(scene, T)))
    t_obs, obs = best(lambda: observation_from_scene(scene, T))
    k = max(len(objs), 1)
    return {"objects": len(objs), "candidates": len(r_new.grasps), "observed_points": len(obs.points_cam),
            "box_filters_only_ms_per_object": round(1e3 * t_old / k, 2),
            "with_observation_ms_per_object": round(1e3 * t_new / k, 2),
            "observation_build_ms_per_scene": round(1e3 * t_obs, 2),
            "ratio_with_vs_without": round(t_new / t_old, 2),
            "accepted_without": int(r_old.survivors.sum()), "accepted_with": int(r_new.survivors.sum())}


def observed_in(code: Path, scene_dir: Path, reps: int) -> dict:
    """``observed_figures`` with the goalgrasp_data of checkout ``code``, in a subprocess (one thread)."""
    import subprocess

    env = dict(os.environ, GG_BENCH_CODE=str(Path(code).resolve()), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    r = subprocess.run([sys.executable, __file__, "--observed-only", "--scene", str(scene_dir), "--repeats", str(reps)],
                       env=env, capture_output=True, text=True, check=True)
    return json.loads(r.stdout)


def compare_previous(previous: Path, scene_dir: Path | None, reps: int, rounds: int = 3) -> dict:
    """The observed-geometry figures of this checkout and of ``previous`` on the same scene,
    alternating ``rounds`` times in one run; the best of each, and their ratio."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        if scene_dir is None:
            from goalgrasp_data.synth.runner import run_synth

            run_synth(Path(tmp), 1, seed=101, mix=(("multi", 1.0),), progress=False)
            scene_dir = sorted(Path(tmp).glob("scene_*"))[0]
        here = Path(__file__).resolve().parents[1]
        runs = {"current": [], "previous": []}
        for _ in range(rounds):
            runs["current"].append(observed_in(here, scene_dir, reps))
            runs["previous"].append(observed_in(previous, scene_dir, reps))
    best = {k: min(v, key=lambda r: r["with_observation_ms_per_object"]) for k, v in runs.items()}
    return {"previous_code": str(previous), "rounds": rounds, "current": best["current"], "previous": best["previous"],
            "previous_over_current": round(best["previous"]["with_observation_ms_per_object"]
                                           / best["current"]["with_observation_ms_per_object"], 2)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--scene", type=Path, default=None,
                    help="a synthetic scene folder for the observed-geometry figures (default: synthesise one)")
    ap.add_argument("--previous", type=Path, default=None,
                    help="a checkout of earlier code: its observed-geometry figures beside this code's, same scene, same run")
    ap.add_argument("--observed-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.observed_only:
        from goalgrasp_data.grasp import GripperSpec
        from goalgrasp_data.synth.catalogue import load_catalogue

        print(json.dumps(observed_figures(args.scene, load_catalogue(), GripperSpec(), args.repeats)))
        return

    from goalgrasp_data.geometry import Box3D, look_at_cam, rot_z
    from goalgrasp_data.grasp import GraspConfig, GripperSpec, ObjectInput, scene_grasps
    from goalgrasp_data.grasp.scene import object_grasps, object_rng
    from goalgrasp_data.grasp.generators import default_registry
    from goalgrasp_data.synth.catalogue import load_catalogue

    cat = load_catalogue()
    gripper = GripperSpec()
    cfg = GraspConfig(samples=42)                 # 12 x 42 x 2 = 1008 box candidates
    reg = default_registry()
    table_from_cam = look_at_cam([0.5, 0.1, 0.5], [0, 0, 0])
    objs = [ObjectInput(Box3D([0, 0, 0.03], [0.158, 0.06, 0.06], rot_z(0.3)), "large_box", 0.8, None, 1),
            ObjectInput(Box3D([0.15, 0.1, 0.0375], [0.075, 0.075, 0.075], np.eye(3)), "apple", 0.9, None, 2),
            ObjectInput(Box3D([-0.15, 0.1, 0.04], [0.116, 0.08, 0.082], np.eye(3)), "mug", 1.0, None, 3),
            ObjectInput(Box3D([0.0, -0.15, 0.006], [0.145, 0.012, 0.012], rot_z(1.0)), "pen", 0.7, None, 4)]

    def timed(fn, reps):
        fn()
        t0 = time.perf_counter()
        for _ in range(reps):
            r = fn()
        return (time.perf_counter() - t0) / reps, r

    t_box, g = timed(lambda: object_grasps(objs[0], objs[1:], table_from_cam, cat, gripper, cfg, reg,
                                           object_rng(0, 1)), args.repeats)
    n_box = len(g)
    size = objs[0].box_table.size
    t_loop, ref = timed(lambda: loop_reference(size, np.zeros(3), np.array([0, 0, -1.0]),
                                               [(o.box_table.center, o.box_table.size) for o in objs[1:]],
                                               gripper, cfg, np.random.default_rng(0)), 3)
    per_class = {}
    for o in objs[1:]:
        t, gg = timed(lambda o=o: object_grasps(o, [x for x in objs if x is not o], table_from_cam, cat, gripper,
                                                cfg, reg, object_rng(0, o.object_id)), args.repeats)
        per_class[o.category] = {"candidates": len(gg), "ms": round(1e3 * t, 3)}
    t_scene, res = timed(lambda: scene_grasps(objs, table_from_cam, cat, gripper, cfg, reg), args.repeats)
    out = {
        "box_object": {"candidates": n_box, "ms": round(1e3 * t_box, 3),
                       "candidates_per_s": round(n_box / t_box)},
        "loop_reference_box_object": {"candidates": len(ref), "ms": round(1e3 * t_loop, 2)},
        "vectorised_speedup_vs_loop": round(t_loop / t_box, 1),
        "other_objects": per_class,
        "scene_4_objects": {"candidates": len(res.grasps), "ms": round(1e3 * t_scene, 3),
                            "candidates_per_s": round(len(res.grasps) / t_scene)},
        "threads": os.environ.get("OMP_NUM_THREADS"),
        "observed_scene": observed_figures(args.scene, cat, gripper, max(3, args.repeats // 5)),
    }
    if args.previous is not None:
        out["observed_vs_previous"] = compare_previous(args.previous, args.scene, max(3, args.repeats // 5))
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
