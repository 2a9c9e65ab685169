"""Benchmark of ``gg-data label``, two figures, each against a reference measured in the same run.

1. Views: how long after the mouse button is released on a finished front box the top and side
   projections are on screen (goal: within 100 ms for a 640x576 capture). Reference: a bare API
   round trip from the page (``GET /api/config``).
2. Suggestions: model pre-labels from the page's request to its answer (goal: <= 2 s on the
   2-core machine, and <= 5x bench_rcv's seconds per scene). Reference: ``benchmarks/bench_rcv.py``
   (RCV alone on 4-object scenes) run in the same run. Also timed: the same server with torch's
   default thread count on the model thread (``--model-threads 0``), the setting that made
   suggestions take 56-163 s under load (``label.model``'s docstring).

Run: .venv/bin/python benchmarks/bench_label.py [--captures 4] [--suggest-runs 3] [--json out.json]

Real parts end to end, the path ``gg-data label`` runs: ``create_app(..., preload_model=True)``
behind uvicorn on 127.0.0.1, Debian's Chromium (headless) driven by Playwright, synthetic 640x576
captures. Views: for every ground-truth object a box is dragged on the RGB view; the page records
the time from mouseup to both projections drawn (``gg.viewsMs``: the views request, PNG decoding
and drawing, then the save). Suggestions: the page's own ``fetch`` of ``POST .../suggest`` (with the
run's token), after the model has loaded at start, at the default score threshold.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402

SUGGEST_JS = """async (cid) => { const c = gg.state().config, t = performance.now();
  const r = await fetch(`/api/captures/${cid}/suggest`, {method: 'POST', headers: {'Content-Type': 'application/json',
    [c.token_header]: c.token}, body: JSON.stringify({})});
  const d = await r.json(); return [performance.now() - t, r.status, d.suggestions ? d.suggestions.length : -1, d.server_ms]; }"""


def stats(xs):
    return {"median": round(float(np.median(xs)), 1), "p90": round(float(np.percentile(xs, 90)), 1),
            "max": round(float(np.max(xs)), 1), "n": len(xs)}


def time_suggestions(app, url, ctx, ids, runs):
    """Page round trips of POST suggest (ms) after the model has loaded, and the load time."""
    t0 = time.time()
    while app.state.runner.status()["phase"] not in ("ready", "error"):
        if time.time() - t0 > 300:
            raise RuntimeError("the model did not load in 300 s")
        time.sleep(0.1)
    page = ctx.new_page()
    page.goto(f"{url}/#{ids[0]}")
    page.wait_for_function("window.gg && window.gg.ready")
    out = []
    for _ in range(runs):
        for cid in ids:
            ms, status, n, server = page.evaluate(SUGGEST_JS, cid)
            assert status == 200, status
            out.append({"capture": cid, "ms": ms, "server_ms": server, "suggestions": n})
    page.close()
    return out, app.state.runner.status()["load_s"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--captures", type=int, default=4)
    ap.add_argument("--suggest-runs", type=int, default=3, help="suggestion requests per capture")
    ap.add_argument("--rcv-scenes", type=int, default=5, help="scenes for the bench_rcv reference")
    ap.add_argument("--skip-default-threads", action="store_true", help="do not time --model-threads 0")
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
    n_objects = [len(read_capture(caps / c).gt.objects) for c in ids]
    app = create_app(caps, preload_model=True)
    views_ms, server_ms, ref_ms = [], [], []
    with browser(tmp / "chromium") as ctx:
        with serve_app(app) as url:
            sug, load_s = time_suggestions(app, url, ctx, ids, args.suggest_runs)
            page = ctx.new_page()
            server = []
            page.on("response", lambda r: server.append(r) if r.url.endswith("/views") else None)
            for cid in ids:
                page.goto(f"{url}/#{cid}")
                page.wait_for_function("window.gg && window.gg.ready && gg.doc() !== null")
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
            page.close()
        app.state.runner.close()
        old = None
        if not args.skip_default_threads:
            for p in caps.glob("*/labels.json"):
                p.unlink()
            app0 = create_app(caps, preload_model=True, model_threads=0)
            with serve_app(app0) as url:
                old, _ = time_suggestions(app0, url, ctx, ids[:2], 1)
            app0.state.runner.close()
    # the reference: RCV alone, bench_rcv.py, in this run
    rcv_json = tmp / "rcv.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_rcv.py"), "--scenes", str(args.rcv_scenes),
                    "--json", str(rcv_json)], check=True, stdout=subprocess.DEVNULL, env={**os.environ})
    rcv = json.loads(rcv_json.read_text())
    views_ms = views_ms[1:]                  # the first one includes the page's first request warm-up
    med = float(np.median(views_ms))
    sug_s = float(np.median([x["ms"] for x in sug])) / 1000
    res = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "cpus": os.cpu_count(),
           "load_avg_1min": round(os.getloadavg()[0], 2), "capture_px": [W, H], "objects_per_capture": n_objects,
           "views": {"boxes": len(views_ms), "mouseup_to_views_ms": stats(views_ms),
                     "server_views_ms_median": round(float(np.median(server_ms)), 1),
                     "reference_api_round_trip_ms_median": round(float(np.median(ref_ms)), 2),
                     "ratio_to_round_trip": round(med / float(np.median(ref_ms)), 1),
                     "goal_ms": 100, "goal_met": bool(np.percentile(views_ms, 90) <= 100)},
           "suggestions": {"model_load_at_start_s": load_s, "page_round_trip_ms": stats([x["ms"] for x in sug]),
                           "server_ms_median": round(float(np.median([x["server_ms"] for x in sug])), 1),
                           "suggestions_per_capture": [x["suggestions"] for x in sug[:len(ids)]],
                           "reference_bench_rcv_s_per_scene": rcv["s_per_scene"],
                           "ratio_to_bench_rcv": round(sug_s / rcv["s_per_scene"], 2),
                           "goal": "<= 2 s and <= 5x bench_rcv", "goal_met": bool(sug_s <= 2 and sug_s <= 5 * rcv["s_per_scene"])}}
    if old:
        res["suggestions"]["torch_default_threads_round_trip_ms"] = stats([x["ms"] for x in old])
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
