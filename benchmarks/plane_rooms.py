"""``gg-data plane`` on the room kinds of ``synth.rooms``: per kind, how often the plane is right
(within 2 deg and 10 mm of the recorded support), refused, or another plane of the room.

Each scene is written as a capture without its ``table_from_cam`` and ``gg-data plane --json``
runs on it as a user would run it: by default, and with ``--up`` set to the true up direction
(what an IMU or a robot's base_from_cam gives).

    .venv/bin/python benchmarks/plane_rooms.py --scenes 6 [--kinds room,tote] [--small] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from goalgrasp_data.cli.plane import plane_cmd
from goalgrasp_data.scene.capture_io import write_capture
from goalgrasp_data.synth.catalogue import load_catalogue
from goalgrasp_data.synth.compose import SynthConfig, make_scene
from goalgrasp_data.synth.rooms import KINDS, DepthNoise, RoomConfig

SMALL = dict(width=320, height=288, fx=252.0, fy=252.0, cx=159.5, cy=143.5)


def _angle(a, b) -> float:
    return float(np.rad2deg(np.arccos(np.clip(np.asarray(a) @ np.asarray(b), -1.0, 1.0))))


def verdict(scene, cap: Path, up: bool) -> str:
    room = scene.gt.extra["room"]
    sp = room["support_plane"]
    args = ["--up", ",".join(f"{x:.9f}" for x in sp["normal_cam"])] if up else []
    r = CliRunner().invoke(plane_cmd, [str(cap), "--json", *args])
    if r.exit_code != 0:
        return "refused"
    T = np.array(json.loads(r.output)["table_from_cam"])
    if _angle(T[2, :3], sp["normal_cam"]) <= 2.0 and abs(T[2, 3] - sp["offset_m"]) <= 0.010:
        return "right"
    for o in room["other_planes"]:
        if _angle(T[2, :3], o["normal_cam"]) <= 5.0 and abs(T[2, 3] - o["offset_m"]) <= 0.03:
            return f"wrong: {o['what']}"
    return f"wrong: {_angle(T[2, :3], sp['normal_cam']):.1f} deg, {1000 * abs(T[2, 3] - sp['offset_m']):.0f} mm"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--small", action="store_true", help="320 x 288 images (the tests' size)")
    a = ap.parse_args()
    cat = load_catalogue()
    size = SMALL if a.small else {}
    tmp = Path(tempfile.mkdtemp(prefix="plane_rooms_"))
    for kind in a.kinds.split(","):
        cfg = SynthConfig(**size, multi_objects=(1, 2), mix=(("single", 1.0), ("multi", 1.0)),
                          room=RoomConfig(kinds=((kind, 1.0),), depth_noise=DepthNoise()))
        rows = {"default": [], "up": []}
        for i in range(a.scenes):
            scene, meshes = make_scene(cat, cfg, a.seed, i)
            cap = tmp / f"{kind}_{i}"
            write_capture(replace(scene, camera=scene.camera.with_table(None)), cap, meshes=meshes)
            for mode in rows:
                rows[mode].append(verdict(scene, cap, mode == "up"))
        for mode, v in rows.items():
            counts = {k: v.count(k) for k in dict.fromkeys(v)}
            print(f"{kind:9s} {mode:8s} " + ", ".join(f"{k} {n}" for k, n in counts.items())
                  + "   [" + "; ".join(f"{i}: {x}" for i, x in enumerate(v)) + "]", flush=True)


if __name__ == "__main__":
    main()
