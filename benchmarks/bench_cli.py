"""Benchmark of the commands a user waits for, as a user runs them: each a fresh process, its wall
time and peak RSS (``os.wait4``'s ``ru_maxrss`` of that process), beside ``python -c "import
numpy"`` in the same run as the floor.

- ``gg-data rcv detect CAP --out b.json`` and ``gg-data grasps CAP --out g.npz`` on a 640x480
  synthetic capture (seed 997, scene 2) and on a 1280x720 capture made from a real one
  (``tests/data/real/<--real>``, 640x480: its middle 640x360 rows, scaled x2, K scaled with them;
  the test data holds no 1280x720 capture);
- ``gg-data label FOLDER`` on a folder of real captures (copies of ``tests/data/real/6dof_*``):
  seconds from start to the first page (``GET /`` answered), to the first suggestion
  (``POST /api/captures/{id}/suggest`` answered, model loaded in the background meanwhile), and
  each later suggestion's own seconds.

Before timing, one untimed ``rcv detect`` fills the ONNX cache (``$GG_DATA_CACHE``; the first run
on a machine exports the networks with torch, README) and the page cache. Threads are what a user
gets (nothing set). Median of ``--repeats`` runs; RSS is the largest.

Run: .venv/bin/python benchmarks/bench_cli.py [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
BIN = Path(sys.executable).parent
GG = str(BIN / "gg-data")


def run_once(cmd: list[str]) -> tuple[float, float, float]:
    """(wall seconds, peak RSS MB, CPU seconds user + system) of one fresh process running
    ``cmd``; raises on failure."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode(errors="replace")
    p.stderr.close()
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}: {err[-2000:]}")
    return wall, ru.ru_maxrss / 1024.0, ru.ru_utime + ru.ru_stime


def measure(cmd: list[str], repeats: int, cleanup=None) -> dict:
    walls, rss, cpu = [], [], []
    for _ in range(repeats):
        if cleanup:
            cleanup()
        w, r, c = run_once(cmd)
        walls.append(w)
        rss.append(r)
        cpu.append(c)
    return {"wall_s": round(statistics.median(walls), 3), "wall_all_s": [round(w, 3) for w in walls],
            "cpu_s": round(statistics.median(cpu), 3), "rss_mb": round(max(rss), 1)}


def synthetic_capture(out: Path) -> Path:
    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth.catalogue import load_catalogue
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    scene, _ = make_scene(load_catalogue(), SynthConfig(), 997, 2)
    return write_capture(scene, out)


def hd_capture(real: Path, out: Path) -> Path:
    """A 1280x720 capture of the real capture ``real`` (640x480): rows 60..420, scaled x2 (RGB
    bilinear, depth nearest so no depth is invented between surfaces), K scaled with it."""
    import dataclasses

    import cv2
    import numpy as np

    from goalgrasp_data.scene.capture_io import read_capture, write_capture

    s = read_capture(real)
    if (s.camera.width, s.camera.height) != (640, 480):
        raise SystemExit(f"{real}: expected a 640x480 capture, got {s.camera.width}x{s.camera.height}")
    rgb = cv2.resize(s.rgb[60:420], (1280, 720), interpolation=cv2.INTER_LINEAR)
    depth = cv2.resize(s.depth[60:420], (1280, 720), interpolation=cv2.INTER_NEAREST)
    K = np.array(s.camera.K, float)
    K[1, 2] -= 60
    K[:2] *= 2.0
    K[0, 2] += 0.5                           # pixel centres at integer coordinates: x2 maps c to 2c + 0.5
    K[1, 2] += 0.5
    cam = dataclasses.replace(s.camera, K=K, width=1280, height=720)
    scene = dataclasses.replace(s, rgb=rgb, depth=depth.astype(np.float32), camera=cam, instance_mask=None, gt=None, workspace=None,
                                name=out.name)
    return write_capture(scene, out)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _post(url: str, body: dict, token: str, timeout: float = 120):
    """A write as the tool's page makes it: JSON, with this server run's token (``/api/config``)."""
    req = urllib.request.Request(url, data=json.dumps(body).encode(),
                                 headers={"content-type": "application/json", "x-gg-token": token})
    return json.loads(urllib.request.urlopen(req, timeout=timeout).read())


def label_once(folder: Path) -> dict:
    """Start ``gg-data label folder``: seconds to the first page and to the first suggestion,
    then each further capture's suggestion; peak RSS of the server."""
    port = free_port()
    t0 = time.perf_counter()
    p = subprocess.Popen([GG, "label", str(folder), "--port", str(port)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        page_s = None
        while time.perf_counter() - t0 < 120:
            try:
                if urllib.request.urlopen(base + "/", timeout=1).status == 200:
                    page_s = time.perf_counter() - t0
                    break
            except OSError:
                time.sleep(0.02)
        if page_s is None:
            raise RuntimeError("gg-data label served no page within 120 s")
        token = json.loads(urllib.request.urlopen(base + "/api/config", timeout=10).read())["token"]
        caps = [c["id"] for c in json.loads(urllib.request.urlopen(base + "/api/captures", timeout=10).read())["captures"]]
        _post(f"{base}/api/captures/{caps[0]}/suggest", {}, token)
        first_s = time.perf_counter() - t0
        each = []
        for cid in caps[1:]:
            t1 = time.perf_counter()
            _post(f"{base}/api/captures/{cid}/suggest", {}, token)
            each.append(time.perf_counter() - t1)
    finally:
        p.terminate()
        _, _, ru = os.wait4(p.pid, 0)
        p.returncode = 0
    return {"first_page_s": page_s, "first_suggestion_s": first_s, "suggestion_s": each,
            "rss_mb": ru.ru_maxrss / 1024.0}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--real", default="6dof_blue_mug", help="the real capture (tests/data/real) made 1280x720")
    ap.add_argument("--label-captures", type=int, default=4, help="real captures in the label folder")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--make-captures", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.make_captures:                       # the child that writes the captures (see below)
        synthetic_capture(args.make_captures / "synth_640x480")
        hd_capture(ROOT / "tests" / "data" / "real" / args.real, args.make_captures / "real_1280x720")
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench_cli_"))
    try:
        # written by a child process: this one stays small, so the commands it forks start from a
        # small image (a child's ru_maxrss counts what it held before exec)
        subprocess.run([sys.executable, __file__, "--real", args.real, "--make-captures", str(tmp)], check=True)
        caps = {"640x480 synthetic": tmp / "synth_640x480", "1280x720 real": tmp / "real_1280x720"}
        label_dir = tmp / "label_caps"
        label_dir.mkdir()
        for d in sorted((ROOT / "tests" / "data" / "real").glob("6dof_*"))[:args.label_captures]:
            shutil.copytree(d, label_dir / d.name)
        run_once([GG, "rcv", "detect", str(caps["640x480 synthetic"]), "--out", str(tmp / "warm.json")])  # cache

        def rm(*paths):
            return lambda: [Path(q).unlink(missing_ok=True) for q in paths]

        res = {"floor (python -c 'import numpy')": measure([sys.executable, "-c", "import numpy"], args.repeats)}
        for name, cap in caps.items():
            b, g = tmp / "b.json", tmp / "g.npz"
            res[f"rcv detect, {name}"] = measure([GG, "rcv", "detect", str(cap), "--out", str(b)], args.repeats, rm(b))
            res[f"grasps, {name}"] = measure([GG, "grasps", str(cap), "--out", str(g)], args.repeats, rm(g))
        labs = [label_once(label_dir) for _ in range(args.repeats)]
        res["label, start to first page"] = {"wall_s": round(statistics.median(x["first_page_s"] for x in labs), 3),
                                             "rss_mb": round(max(x["rss_mb"] for x in labs), 1)}
        res["label, start to first suggestion"] = {
            "wall_s": round(statistics.median(x["first_suggestion_s"] for x in labs), 3),
            "rss_mb": round(max(x["rss_mb"] for x in labs), 1)}
        later = [s for x in labs for s in x["suggestion_s"]]
        if later:
            res["label, each later suggestion"] = {"wall_s": round(statistics.median(later), 3),
                                                   "max_s": round(max(later), 3)}
        floor = res["floor (python -c 'import numpy')"]["wall_s"]
        width = max(len(k) for k in res)
        cfloor = res["floor (python -c 'import numpy')"]["cpu_s"]
        print(f"{'command':{width}}  wall s  x floor   CPU s  x floor  peak RSS MB")
        for k, v in res.items():
            rss = f"{v['rss_mb']:11.0f}" if "rss_mb" in v else ""
            cpu = f"{v['cpu_s']:6.2f}  {v['cpu_s'] / cfloor:7.1f}" if "cpu_s" in v else " " * 15
            print(f"{k:{width}}  {v['wall_s']:6.2f}  {v['wall_s'] / floor:7.1f}  {cpu}  {rss}")
        out = {"machine": {"cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                           "python": platform.python_version(), "platform": platform.platform(),
                           "load_avg_start": os.getloadavg()},
               "repeats": args.repeats, "results": res}
        if args.json:
            args.json.write_text(json.dumps(out, indent=1))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
