"""Benchmark of ``gg-data label``: how long after the mouse button is released on a finished front
box the top and side projections are on screen (issue goal: within 100 ms for a 640x576 capture).

Run: .venv/bin/python benchmarks/bench_label.py [--captures 4] [--json out.json]

Real parts end to end: the uvicorn server on 127.0.0.1, Debian's Chromium (headless) driven by
Playwright, synthetic 640x576 captures. For every ground-truth object a box is dragged on the RGB
view; the page records the time from mouseup to both projections drawn (``gg.viewsMs``: the save,
the views request, PNG decoding and drawing). Also reported: the server's own time per views
request (frustum, two renders, two PNG encodes) and, as the reference measured in the same run,
a bare API round trip from the page (``GET /api/config``), so the figure can be read as a ratio.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--captures", type=int, default=4)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from browser import browser, drag, serve_app

    from goalgrasp_data.label.app import create_app
    from goalgrasp_data.rcv.labels import labels_json_from_gt
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.synth.runner import run_synth

    tmp = Path(tempfile.mkdtemp(prefix="bench_label_"))
    caps = tmp / "caps"
    run_synth(caps, args.captures, seed=5, mix=(("multi", 1.0),), progress=False)
    ids = sorted(p.name for p in caps.glob("scene_*"))
    W, H = read_capture(caps / ids[0]).camera.width, read_capture(caps / ids[0]).camera.height
    app = create_app(caps)
    views_ms, server_ms, ref_ms = [], [], []
    with serve_app(app) as url, browser(tmp / "chromium") as ctx:
        page = ctx.new_page()
        server = []
        page.on("response", lambda r: server.append(r) if r.url.endswith("/views") else None)
        for cid in ids:
            page.goto(f"{url}/#{cid}")
            page.wait_for_function("window.gg && window.gg.ready")
            doc = labels_json_from_gt(read_capture(caps / cid), np.random.default_rng(0))
            for o in doc["objects"]:
                page.keyboard.press("Escape")
                n = page.evaluate("gg.viewsMs.length")
                u0, v0, u1, v1 = o["front"]
                drag(page, page.evaluate(f"gg.imageToClient({u0}, {v0})"), page.evaluate(f"gg.imageToClient({u1}, {v1})"))
                page.wait_for_function(f"gg.viewsMs.length > {n}")
                views_ms.append(page.evaluate("gg.viewsMs[gg.viewsMs.length - 1]"))
                page.evaluate("gg.idle()")
            ref_ms += page.evaluate("""async () => { const out = [];
                for (let i = 0; i < 20; i++) { const t = performance.now(); await (await fetch('/api/config')).json();
                out.push(performance.now() - t); } return out; }""")
        server_ms = [r.json()["server_ms"] for r in server]
    views_ms = views_ms[1:]                  # the first one includes the page's first request warm-up
    med = float(np.median(views_ms))
    res = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "capture_px": [W, H],
           "boxes": len(views_ms), "mouseup_to_views_ms": {"median": round(med, 1), "p90": round(float(np.percentile(views_ms, 90)), 1),
                                                            "max": round(float(np.max(views_ms)), 1)},
           "server_views_ms_median": round(float(np.median(server_ms)), 1),
           "reference_api_round_trip_ms_median": round(float(np.median(ref_ms)), 2),
           "ratio_to_round_trip": round(med / float(np.median(ref_ms)), 1),
           "goal_ms": 100, "goal_met": bool(np.percentile(views_ms, 90) <= 100)}
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
