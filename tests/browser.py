"""Helpers for the browser tests: the label app on a free port in a thread, and Debian's Chromium
driven by Playwright (STACK.md: no browser download; headless, no sandbox as root, no background
networking)."""

from __future__ import annotations

import os
import shutil
import socket
import threading
import time
from contextlib import contextmanager

import numpy as np

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--no-first-run", "--disable-sync", "--disable-quic"]


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serve_app(app):
    """Run a FastAPI app with uvicorn on 127.0.0.1:<free port> in a thread; yields the base URL."""
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.time() + 20
    while not server.started:
        if time.time() > deadline:
            raise RuntimeError("label server did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        t.join(10)


#: how long a browser action or wait may take before the test fails (milliseconds)
BROWSER_TIMEOUT_MS = 120_000


@contextmanager
def browser(user_data_dir):
    """A headless Chromium (Debian's) driven by Playwright."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(user_data_dir), executable_path=chromium_path(), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1500, "height": 860}, env={**os.environ, "HOME": str(user_data_dir)})
        # a wait that fails fails at the same point however long it waits; a loaded CI machine
        # (model inference in the server, other jobs) can take more than Playwright's 30 s default
        ctx.set_default_timeout(BROWSER_TIMEOUT_MS)
        try:
            yield ctx
        finally:
            ctx.close()


def open_capture(ctx, url: str, capture_id: str):
    """A new page of the label app at ``capture_id``, ready; returns ``(page, errors)``: the
    page's uncaught script errors as they come."""
    page = ctx.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{url}/#{capture_id}")
    page.wait_for_function("window.gg && window.gg.ready")
    return page, errors


def drag(page, start, end, steps: int = 8, button: str = "left"):
    """A mouse drag between two client points."""
    page.mouse.move(*start)
    page.mouse.down(button=button)
    page.mouse.move(*end, steps=steps)
    page.mouse.up(button=button)


def img(page, u, v):
    return page.evaluate(f"gg.imageToClient({u}, {v})")


def view(page, name, u, v):
    return page.evaluate(f"gg.viewToClient('{name}', {u}, {v})")


def draw_object(page, o, levels: int = 2):
    """Label one object through every level with the mouse, from its label record ``o`` (front
    box and per-level top and side boxes, as ``rcv.labels.labels_json_from_gt`` writes them)."""
    u0, v0, u1, v1 = o["front"]
    page.keyboard.press("b")                      # a new box even where it starts on another one
    drag(page, img(page, u0, v0), img(page, u1, v1))
    for k in range(1, levels + 1):
        page.wait_for_function(f"gg.state().cross && gg.state().cross.level === {k}")
        # the projections are on screen: the top and side canvases show points (not all black)
        lit = page.evaluate("""['top', 'side'].map(n => { const c = document.getElementById(n);
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n_ = 0;
            for (let i = 0; i < d.length; i += 4) n_ += (d[i] + d[i + 1] + d[i + 2]) > 0; return n_; })""")
        assert min(lit) > 200, lit
        lev = o["levels"][k - 1]
        cu, cv, w, h, a = lev["top"]
        # draw the footprint axis-aligned, then rotate it with the keys; from level 2 on the
        # previous box is already drawn as a starting point, so "b" first: draw a new one
        page.keyboard.press("b")
        drag(page, view(page, "top", cu - w / 2, cv - h / 2), view(page, "top", cu + w / 2, cv + h / 2))
        turns = int(round(np.rad2deg(a)))
        for _ in range(abs(turns) // 5):
            page.keyboard.press("]" if turns > 0 else "[")
        for _ in range(abs(turns) % 5):
            page.keyboard.press("}" if turns > 0 else "{")
        sb = lev["side"]
        page.keyboard.press("b")
        drag(page, view(page, "side", sb[0], sb[1]), view(page, "side", sb[2], sb[3]))
        page.keyboard.press("Enter")
    page.wait_for_function(f"gg.doc().objects.some(x => x.levels.length === {levels} && "
                           f"Math.abs(x.front[0] - {u0}) < 2)")
    page.evaluate("gg.idle()")
