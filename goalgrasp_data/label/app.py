"""The labelling tool's web app: FastAPI serving ``annotate/`` and a small JSON API.

Endpoints (all JSON; a capture id is a folder name under the captures root):

* ``GET /api/config`` classes, recursion levels, keyboard shortcuts, the model, limits, and the
  write token of this server run.
* ``GET /api/captures`` every capture with its status (``empty``, ``in progress``, ``done``),
  object count, and progress.  ``GET /api/model`` the model's phase (loading, running...).
* ``GET /api/captures/{id}/image`` the RGB image.  ``GET /api/captures/{id}/labels`` its labels.
* ``PUT /api/captures/{id}/labels`` ``{"base_revision": n, "doc": {...}}``: checked, then saved
  atomically; 409 if the file moved on past ``n`` (another tab saved), 422 if the document is bad.
* ``POST /api/captures/{id}/views`` ``{"front": [u0, v0, u1, v1], "levels": [...]}``: the next
  level's top and side projections (or the final box), ``views.next_level``.
* ``POST /api/captures/{id}/suggest`` ``{"min_score": s}``: model pre-labels (``views.suggestions``).
* ``POST /api/export`` ``{"format": "yolo" | "coco", "include": "done" | "all"}``: writes under
  ``ROOT/exports/``; captures that cannot be read are skipped and listed.
* ``POST /api/import`` ``{"format": ..., "files": {name: text}}``: merges RGB boxes (interchange).
* ``POST /api/reclass`` ``{"from": A, "to": B}``: every object of class A in the folder becomes B
  (a class of this server's catalogue), all images saved together or none.

A local server is still a server: any web page the user opens may send requests to 127.0.0.1.
So (``Guard``) every request must name one of the hosts the server is bound for in its ``Host``
header (DNS rebinding), every write (any method but GET / HEAD) must be ``application/json``
and carry this run's token in ``X-GG-Token`` (a header no other origin can send without a CORS
preflight, which the server never grants), a write with an ``Origin`` must come from the
server's own origin, and a body is at most ``max_body_bytes``.

Errors: 400 a bad capture name (a path) or host, 403 a refused write, a link out of the
captures folder or a capture folder that is a link, 404 no such capture, 409 a stale save, 413 a
body or document over the limits, 415 a write that is not JSON, 422 bad input (corrupt image,
missing depth, bad JSON, NaN, a number out of range, a box with no area, a labels.json that is
not a regular file), each with ``detail`` naming the file or field; nothing is written on an
error. Saves and imports pass the one label validator (``rcv.label_doc``); an import is all or
nothing. ``GET .../labels`` also serves a saved document that fails the validator (one the
older code wrote, or one labelled under another catalogue), with its ``problems`` and the
objects whose class is not one of the server's (``outside``), so the user can fix it: a save goes
through when every object it changes is valid; an object kept exactly as the file holds it keeps
a class of another catalogue without blocking it (re-classing or deleting one object saves),
while any other problem of it still refuses the save.
"""

from __future__ import annotations

import json
import os
import secrets
import time
from pathlib import Path

from goalgrasp_data.errors import CaptureError, GGDataError
from goalgrasp_data.resources import data_dir

ANNOTATE_DIR = data_dir("annotate")
#: default keyboard shortcuts (action -> key, as KeyboardEvent.key; "ctrl+" prefix for Ctrl/Cmd)
DEFAULT_KEYS = {
    "draw": "b", "next": "n", "previous": "p", "next_unlabelled": "u", "save": "ctrl+s",
    "undo": "ctrl+z", "redo": "ctrl+y", "delete": "Delete", "accept_suggestion": "a",
    "suggest": "m", "reviewed": "r", "rotate_left": "[", "rotate_right": "]", "reset_zoom": "0",
    "next_object": "Tab", "cancel": "Escape", "class_picker": "c", "turn_top": "t",
}
#: hosts every server accepts (loopback); the ``--host`` it binds and ``--allow-host`` add to them
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
TOKEN_HEADER = "x-gg-token"
#: limits of one request (configurable: ``gg-data label --max-body-mb / --max-objects``)
DEFAULT_MAX_BODY_BYTES = 16 * 1024 * 1024
DEFAULT_MAX_OBJECTS = 500


def load_keys(path: str | Path | None) -> dict:
    """The shortcuts: ``DEFAULT_KEYS`` updated by a YAML mapping ``action: key`` from ``path``."""
    keys = dict(DEFAULT_KEYS)
    if path is None:
        return keys
    from goalgrasp_data.config_io import load_yaml_file
    from goalgrasp_data.errors import ConfigError

    data = load_yaml_file(path) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping 'action: key', got {type(data).__name__}")
    unknown = sorted(set(data) - set(DEFAULT_KEYS))
    if unknown:
        raise ConfigError(f"{path}: unknown actions {unknown}; known: {sorted(DEFAULT_KEYS)}")
    keys.update({k: str(v) for k, v in data.items()})
    clash = {v for v in keys.values() if list(keys.values()).count(v) > 1}
    if clash:
        raise ConfigError(f"{path}: keys {sorted(clash)} are bound to more than one action")
    return keys


def host_of(value: str) -> str:
    """The host name of a ``Host`` or ``Origin`` value, lower case, without port or brackets
    (``[::1]:8765`` -> ``::1``, ``LocalHost:80`` -> ``localhost``, ``http://a:1`` -> ``a``)."""
    v = value.strip().lower()
    if "://" in v:
        v = v.split("://", 1)[1].split("/", 1)[0]
    if v.startswith("["):
        return v[1:v.index("]")] if "]" in v else v
    return v.rsplit(":", 1)[0] if v.count(":") == 1 else v


class Guard:
    """ASGI middleware in front of the app (module docstring): the Host check, the body limit,
    and, for writes, the JSON content type, the token, the Origin, and no NaN / Infinity in the
    body (422 naming the field, before any handler runs). Refusals are counted in ``refused``
    (reason -> count) so a test can see that a request arrived and was turned away."""

    def __init__(self, app, hosts: set[str], token: str, max_body_bytes: int):
        self.app, self.hosts, self.token, self.max_body = app, hosts, token, int(max_body_bytes)
        self.refused: dict[str, int] = {}

    async def _refuse(self, send, status: int, reason: str, detail: str):
        self.refused[reason] = self.refused.get(reason, 0) + 1
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        host = headers.get("host", "")
        if host_of(host) not in self.hosts:
            return await self._refuse(send, 400, "host", f"Host {host!r} is not one this server is bound for "
                                      f"({', '.join(sorted(self.hosts))}); open the tool at one of those, or start it "
                                      f"with --allow-host NAME")
        if scope["method"] in ("GET", "HEAD"):
            return await self.app(scope, receive, send)
        origin = headers.get("origin")
        if origin is not None and (origin == "null" or host_of(origin) != host_of(host)
                                   or origin.split("://", 1)[-1].rstrip("/") != host.lower()):
            return await self._refuse(send, 403, "origin", f"a write from {origin} was refused: only the tool's own page "
                                      f"(http://{host}) may change labels")
        ctype = headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            return await self._refuse(send, 415, "content-type", f"writes must be application/json, got {ctype or 'none'!r}")
        if not secrets.compare_digest(headers.get(TOKEN_HEADER, ""), self.token):
            return await self._refuse(send, 403, "token", "this write lacks the token of this server run "
                                      f"({TOKEN_HEADER} header, given by GET /api/config to the tool's page); reload the page")
        n = headers.get("content-length")
        if n is not None and n.isdigit() and int(n) > self.max_body:
            return await self._refuse(send, 413, "size", _too_big(int(n), self.max_body))
        chunks, size = [], 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            size += len(chunks[-1])
            if size > self.max_body:
                return await self._refuse(send, 413, "size", _too_big(size, self.max_body, "at least "))
            if not msg.get("more_body"):
                break
        body = b"".join(chunks)
        try:
            parsed = json.loads(body) if body else None
        except (ValueError, RecursionError) as e:       # also an integer of more than 4300 digits
            return await self._refuse(send, 422, "json", f"the body is not JSON ({str(e)[:200]}); nothing was written")
        from goalgrasp_data.rcv.label_doc import first_bad_number

        bad = first_bad_number(parsed)
        if bad:
            return await self._refuse(send, 422, "non-finite", f"{bad[0]}: {bad[1]}; nothing was written")
        sent = False

        async def replay():
            nonlocal sent
            if sent:
                return await receive()
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}

        return await self.app(scope, replay, send)


def _machine_names() -> set[str]:
    """This machine's host name, full name and IPv4 addresses (lower case), as far as it knows them."""
    import socket

    names = {socket.gethostname(), socket.getfqdn()}
    try:
        names |= set(socket.gethostbyname_ex(socket.gethostname())[2])
    except OSError:
        pass
    return {n.lower() for n in names if n}


def _too_big(n: int, limit: int, pre: str = "") -> str:
    return (f"the request is {pre}{n / 1e6:.1f} MB, over this server's limit of {limit / 1e6:.1f} MB; nothing was "
            f"written (start the tool with a larger --max-body-mb, or split the import)")


def create_app(captures_dir: str | Path, model_dir: str | Path | None = None, keys: dict | None = None,
               classes: list[str] | None = None, *, host: str = "127.0.0.1", allow_hosts=(),
               max_body_bytes: int = DEFAULT_MAX_BODY_BYTES, max_objects: int = DEFAULT_MAX_OBJECTS,
               preload_model: bool = False, model_threads: int = 1, prefetch: bool = False):
    """The app over ``captures_dir`` (an ASGI app: ``Guard`` around FastAPI). ``model_dir``: an
    RCV model for pre-labels (None: the shipped model; one whose classes are not all ``classes``
    suggests the shape classes of its boxes, ``label.model``), loaded at start when
    ``preload_model``, else on first use, and run on one thread of ``model_threads`` torch threads
    (``label.model``). ``host`` is the address the server binds; it, the loopback names and
    ``allow_hosts`` are the hosts accepted. ``max_body_bytes`` bounds a request body and
    ``max_objects`` the objects of one image (413 beyond). ``prefetch``: an image opened (its
    labels read) is detected in the background while the model is idle, so its suggestions are
    there when asked for (``ModelRunner.prefetch``; ``gg-data label`` does)."""
    from fastapi import Body, FastAPI, HTTPException, Request
    from fastapi.responses import FileResponse, JSONResponse
    from fastapi.staticfiles import StaticFiles

    from goalgrasp_data.label import interchange
    from goalgrasp_data.label.document import check_doc, doc_status, incomplete, progress, select_docs
    from goalgrasp_data.label.model import ModelRunner
    from goalgrasp_data.label.store import Conflict, Forbidden, LabelStore, NotFound, Outside
    from goalgrasp_data.label.views import SceneCache, box_json, final_box, next_level
    from goalgrasp_data.rcv.label_doc import MAX_JSON_INT, check_box3d
    from goalgrasp_data.rcv.labels import LEVELS
    from goalgrasp_data.synth.catalogue import load_catalogue

    store = LabelStore(captures_dir)
    cache = SceneCache()
    classes = list(classes or load_catalogue().names())
    keys = dict(keys or DEFAULT_KEYS)
    if model_dir is not None:           # a bad or pickled (legacy) model folder is refused before serving
        from goalgrasp_data.rcv.detect import RCVModel

        RCVModel(model_dir)
    runner = ModelRunner(model_dir, classes, model_threads)
    if preload_model:
        runner.load()
    token = secrets.token_urlsafe(24)
    app = FastAPI(title="gg-data label", docs_url="/api/docs", openapi_url="/api/openapi.json")

    def status_of(e: Exception) -> int:
        if isinstance(e, interchange.LabelTooLarge):
            return 413
        if isinstance(e, Outside):
            return 403
        if isinstance(e, Forbidden):
            return 400
        if isinstance(e, NotFound):
            return 404
        if isinstance(e, Conflict):
            return 409
        return 422

    def clean(msg: str) -> str:
        return msg.replace(str(store.root.parent) + "/", "")

    @app.exception_handler(GGDataError)
    async def _gg_error(request: Request, e: GGDataError):
        body = {"detail": clean(str(e))}
        if isinstance(e, Conflict):
            body["current"] = e.current
        return JSONResponse(body, status_code=status_of(e))

    @app.exception_handler(OSError)
    async def _os_error(request: Request, e: OSError):
        # a full disk or a read-only folder while saving: the store has put every file back
        what = f" ({Path(e.filename).name})" if getattr(e, "filename", None) else ""
        return JSONResponse({"detail": f"{request.url.path}: {e.strerror or e}{what}; the label files are as they "
                                       "were before this request"}, status_code=500)

    def scene_of(cid: str):
        folder = store.folder(cid)
        try:
            return cache.get(folder)
        except CaptureError as e:
            raise CaptureError(store.rel(e.path), e.problem) from None
        except ValueError as e:
            raise CaptureError(f"{cid}/", str(e)) from None

    @app.get("/api/config")
    def config():
        return {"classes": classes, "levels": LEVELS, "keys": keys, "root": store.root.name,
                "model": str(model_dir) if model_dir else "shipped RCV model", "token": token,
                # a model of other classes suggests shape classes (unknown:<shape_class>) to class
                "model_shapes": bool(runner.outside), "unknown_prefix": "unknown:",
                "token_header": TOKEN_HEADER, "min_score": runner.detect_conf,
                "limits": {"max_body_bytes": max_body_bytes, "max_objects": max_objects}}

    @app.get("/api/model")
    def model_status():
        return runner.status()

    def item(cid: str, d: dict) -> dict:
        return {"id": cid, "status": doc_status(d), "reviewed": bool(d.get("reviewed")),
                "objects": len(d.get("objects", [])), "incomplete": incomplete(d)}

    @app.get("/api/captures")
    def captures():
        docs, bad = store.read_all()
        items = [item(cid, d) for cid, d in docs.items()]
        items += [{"id": cid, "status": "error", "error": clean(msg), "reviewed": False, "objects": 0, "incomplete": 0}
                  for cid, msg in bad.items()]
        items.sort(key=lambda x: x["id"])
        return {"captures": items, "progress": progress(docs), "unreadable": len(bad)}

    @app.get("/api/captures/{cid}/image")
    def image(cid: str):
        scene_of(cid)                                   # refuses a corrupt capture with a 422
        from goalgrasp_data.scene.capture_io import find_rgb

        p = store.file(cid, find_rgb(store.folder(cid)).name)
        return FileResponse(p, media_type="image/png" if p.suffix == ".png" else "image/jpeg",
                            headers={"Cache-Control": "no-cache"})

    def outside(doc: dict) -> list[dict]:
        """The objects of ``doc`` whose class is not one of this server's classes (labelled under
        another catalogue): the page names them and offers re-class or delete."""
        return [{"id": o.get("id"), "category": o.get("category")} for o in doc.get("objects", [])
                if isinstance(o, dict) and o.get("category") not in classes]

    def feedback_all(scene, T, doc: dict) -> dict:
        out = {}
        for o in doc.get("objects", []):
            try:
                out[o["id"]] = _box_feedback(scene, T, o)
            except (ValueError, KeyError, TypeError, IndexError, GGDataError):   # a level that does not lift
                out[o["id"]] = None
        return out

    def scene_key(cid: str):
        return (cid,) + SceneCache._key(store.folder(cid))

    @app.get("/api/captures/{cid}/labels")
    def get_labels(cid: str):
        scene, T = scene_of(cid)
        doc = store.read(cid)
        if prefetch:
            runner.prefetch(scene, T, scene_key(cid))
        problems = check_doc(doc, classes, scene.camera.width, scene.camera.height)
        return {"doc": doc, "width": scene.camera.width, "height": scene.camera.height, "status": doc_status(doc),
                "problems": problems, "outside": outside(doc), "classes": classes,
                "boxes": feedback_all(scene, T, doc) if not problems or all("/category:" in p for p in problems) else {}}

    def _box_feedback(scene, T, o):
        b = final_box(T, o)
        if b is None:
            return None
        from goalgrasp_data.geometry.transforms import invert_rigid
        from goalgrasp_data.label.views import wireframe_px

        return {"box_table": box_json(b), "wireframe": wireframe_px(b, scene.camera.K, invert_rigid(T))}

    def unchanged(doc: dict, saved: dict) -> set[int]:
        """Indices of the objects of ``doc`` that are in the saved file as they are (by id, the
        derived ``box_table`` aside): their problems (a class of another catalogue, say) were
        there before and do not block a save that fixes another object."""
        def bare(o):
            return {k: v for k, v in o.items() if k != "box_table"} if isinstance(o, dict) else o
        old = {o.get("id"): bare(o) for o in saved.get("objects", []) if isinstance(o, dict)}
        objs = doc.get("objects") if isinstance(doc.get("objects"), list) else []
        return {i for i, o in enumerate(objs) if isinstance(o, dict) and o.get("id") in old and old[o["id"]] == bare(o)}

    @app.put("/api/captures/{cid}/labels")
    def put_labels(cid: str, body: dict = Body(...)):
        scene, T = scene_of(cid)
        base = body.get("base_revision") if isinstance(body, dict) else None
        if not isinstance(body, dict) or "doc" not in body or isinstance(base, bool) or not isinstance(base, int) or not 0 <= base <= MAX_JSON_INT:
            raise HTTPException(422, f"body must be {{\"base_revision\": int in [0, {MAX_JSON_INT}], \"doc\": {{...}}}}")
        doc = body["doc"]
        if not isinstance(doc, dict):
            raise HTTPException(422, "doc must be a labels.json object")
        n = len(doc["objects"]) if isinstance(doc.get("objects"), list) else 0
        if n > max_objects:
            raise HTTPException(413, f"{cid}/labels.json not saved: {n} objects, over this server's limit of "
                                f"{max_objects} per image (start the tool with a larger --max-objects)")
        doc = dict(doc)
        doc.pop("revision", None)
        doc.setdefault("schema_version", "1.1.0")
        problems = check_doc(doc, classes, scene.camera.width, scene.camera.height)
        try:
            saved_doc = store.read(cid)
        except GGDataError:
            saved_doc = {}
        keep = unchanged(doc, saved_doc) if problems else set()
        if keep:
            # an object carried over unchanged keeps a class of another catalogue (its only
            # problem that does not block); every other object, every other problem and the
            # document itself are checked in full (the changed objects on a copy without the others)
            def index(p):
                part = p.split("/")
                return int(part[1]) if p.startswith("objects/") and len(part) > 2 and part[1].isdigit() else None

            rest = dict(doc, objects=[o for i, o in enumerate(doc["objects"]) if i not in keep])
            problems = check_doc(rest, classes, scene.camera.width, scene.camera.height)
            problems += [p for p in check_doc(doc, None, scene.camera.width, scene.camera.height)
                         if (index(p) is None or index(p) in keep or "/id:" in p) and p not in problems]
        if problems:
            raise HTTPException(422, f"{cid}/labels.json not saved: " + "; ".join(problems[:5]))
        import numpy as np

        for i, o in enumerate(doc["objects"]):         # the lifted box is derived: recompute it
            where = f"objects/{i}/levels/{len(o.get('levels', [])) - 1}"
            try:
                b = final_box(T, o)
            except ValueError as e:
                if i in keep:
                    continue
                raise HTTPException(422, f"{cid}/labels.json not saved: {where} does not lift to a box ({e})") from None
            if b is None:
                o.pop("box_table", None)
                continue
            bad = (["not finite"] if not all(np.isfinite(a).all() for a in (b.center, b.size, b.R))
                   else check_box3d(box_json(b), "box"))
            if bad and i in keep:
                continue
            if bad:
                raise HTTPException(422, f"{cid}/labels.json not saved: {where} lifts to a box out of range "
                                    f"({'; '.join(bad)}): check its top and side boxes and its view's scale_m")
            o["box_table"] = box_json(b)
        saved = store.write(cid, doc, body["base_revision"])
        return {"doc": saved, "status": doc_status(saved), "outside": outside(saved),
                "boxes": feedback_all(scene, T, saved)}

    @app.post("/api/reclass")
    def reclass(body: dict = Body(...)):
        """Every object of class ``from`` in the folder becomes class ``to`` (one of this server's
        classes): one all-or-nothing save of every image holding one (``write_many``)."""
        src, dst = body.get("from"), body.get("to")
        if not isinstance(src, str) or not src or len(src) > 200:
            raise HTTPException(422, f"from must be a class name, got {src!r}")
        if dst not in classes:
            raise HTTPException(422, f"to must be one of {classes}, got {dst!r}")
        docs, bad = store.read_all()
        saves = {}
        for cid, d in docs.items():
            objs = d.get("objects", [])
            if any(isinstance(o, dict) and o.get("category") == src for o in objs):
                new = dict(d, objects=[dict(o, category=dst) if isinstance(o, dict) and o.get("category") == src else o
                                       for o in objs])
                new.pop("revision", None)
                saves[cid] = (new, int(d.get("revision", 0)))
        written = store.write_many(saves) if saves else {}
        n = sum(1 for cid in saves for o in docs[cid]["objects"] if isinstance(o, dict) and o.get("category") == src)
        return {"from": src, "to": dst, "images": sorted(written), "objects": n,
                "unreadable": {cid: clean(m) for cid, m in sorted(bad.items())}}

    @app.post("/api/captures/{cid}/views")
    def views(cid: str, body: dict = Body(...)):
        import numpy as np

        t0 = time.perf_counter()
        scene, T = scene_of(cid)
        front, levels = body.get("front"), body.get("levels", [])
        if (not isinstance(front, list) or len(front) != 4
                or not all(isinstance(x, (int, float)) for x in front)):
            raise HTTPException(422, "front must be [u0, v0, u1, v1] pixels")
        probe = {"schema_version": "1.1.0", "image": "rgb.png",
                 "objects": [{"id": 1, "category": classes[0], "front": front, "levels": levels}]}
        problems = check_doc(probe, classes, scene.camera.width, scene.camera.height)
        if problems:
            raise HTTPException(422, "; ".join(p.replace("objects/0/", "") for p in problems[:5]))
        others = body.get("others", [])
        if not isinstance(others, list) or len(others) > max_objects:
            raise HTTPException(422, f"others must be a list of at most {max_objects} boxes")
        from goalgrasp_data.geometry import Box3D

        boxes = []
        for i, b in enumerate(others):                 # the other objects' 3D boxes: their points are dimmed
            try:
                ok = (isinstance(b, dict) and np.shape(b["center"]) == (3,) and np.shape(b["size"]) == (3,)
                      and np.shape(b["R"]) == (3, 3))
                bad = check_box3d(b, f"others/{i}") if ok else [f"others/{i}: must be {{center: [3], size: [3], R: [3x3]}}"]
            except (KeyError, TypeError, ValueError):
                bad = [f"others/{i}: must be {{center: [3], size: [3], R: [3x3]}} numbers"]
            if bad:
                raise HTTPException(422, "; ".join(bad[:3]))
            boxes.append(Box3D.from_dict(b))
        out = next_level(scene, T, front, levels, boxes)
        out["server_ms"] = round(1000 * (time.perf_counter() - t0), 2)
        return out

    @app.post("/api/captures/{cid}/suggest")
    def suggest(cid: str, body: dict = Body(default={})):
        scene, T = scene_of(cid)
        t = (body or {}).get("min_score")
        if t is not None and (not isinstance(t, (int, float)) or not 0 <= t <= 1):
            raise HTTPException(422, f"min_score must be a number in [0, 1], got {t!r}")
        t0 = time.perf_counter()
        sug = runner.suggest(scene, T, t, key=scene_key(cid))
        for s in sug:
            s["feedback"] = _box_feedback(scene, T, s)
        st = runner.status()
        return {"suggestions": sug, "server_ms": round(1000 * (time.perf_counter() - t0), 1),
                "min_score": runner.detect_conf if t is None else t, "model_load_s": st["load_s"]}

    @app.post("/api/export")
    def export(body: dict = Body(...)):
        fmt, include = body.get("format"), body.get("include", "done")
        if fmt not in ("yolo", "coco"):
            raise HTTPException(422, f"format must be 'yolo' or 'coco', got {fmt!r}")
        if include not in ("done", "all"):
            raise HTTPException(422, f"include must be 'done' or 'all', got {include!r}")
        vf = body.get("val_fraction", 0.2)
        if not isinstance(vf, (int, float)) or not 0 <= vf <= 1:
            raise HTTPException(422, f"val_fraction must be a number in [0, 1], got {vf!r}")
        docs, bad = store.read_all()
        out_dir = store.root / "exports"
        if out_dir.is_symlink() or (out_dir.exists() and not store.inside(out_dir)):
            raise Outside(f"{store.root.name}/exports is a link; exports are written only inside the captures folder")
        out_dir.mkdir(exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        docs, not_taken, notes = select_docs(docs, include)
        # a new name per export: two exports in the same second get -2, -3, ... (never replaced)
        suffix = "" if fmt == "yolo" else ".json"
        out = next(p for p in (out_dir / f"{fmt}-{stamp}{f'-{i}' if i > 1 else ''}{suffix}" for i in range(1, 10 ** 6))
                   if not os.path.lexists(p))
        if fmt == "yolo":
            counts = interchange.export_yolo(store, docs, classes, out, float(vf))
        else:
            counts = interchange.export_coco(store, docs, classes, out)
        skipped = {cid: clean(m) for cid, m in bad.items()} | counts.pop("skipped", {})
        return {"path": store.rel(out), "counts": counts, "include": include, "skipped": dict(sorted(skipped.items())),
                "not_taken": not_taken, "notes": notes}

    @app.post("/api/import")
    def import_(body: dict = Body(...)):
        fmt, files = body.get("format"), body.get("files")
        if not isinstance(files, dict) or not all(isinstance(v, str) for v in files.values()):
            raise HTTPException(422, "files must be {name: text}")
        sizes = interchange.image_sizes(store)         # linked capture folders left out (named in the reply)
        if fmt == "yolo":
            boxes, unmatched = interchange.parse_yolo(files, classes, sizes)
        elif fmt == "coco":
            if len(files) != 1:
                raise HTTPException(422, "COCO import takes one JSON file")
            (name, text), = files.items()
            boxes, unmatched = interchange.parse_coco(text, classes, set(sizes), name)
        else:
            raise HTTPException(422, f"format must be 'yolo' or 'coco', got {fmt!r}")
        return interchange.apply_import(store, boxes, unmatched, max_objects, classes)

    app.state.store = store
    app.state.runner = runner
    app.state.token = token
    app.mount("/", StaticFiles(directory=str(ANNOTATE_DIR), html=True), name="annotate")
    hosts = {h.lower().strip("[]") for h in (*LOOPBACK_HOSTS, host, *allow_hosts)}
    if host in ("0.0.0.0", "::", ""):                   # every interface: the machine's own names and addresses
        hosts |= _machine_names()
    guard = Guard(app, hosts, token, max_body_bytes)
    guard.state = app.state
    return guard


def serve(captures_dir, host: str = "127.0.0.1", port: int = 8765, model_dir=None, keys_file=None, log_level="warning",
          **kw):
    """Run the app with uvicorn (blocking); ``kw`` goes to ``create_app``."""
    import uvicorn

    app = create_app(captures_dir, model_dir, load_keys(keys_file), host=host, preload_model=True, **kw)
    uvicorn.run(app, host=host, port=port, log_level=log_level)
