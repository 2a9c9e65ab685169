"""The labelling tool's web app: FastAPI serving ``annotate/`` and a small JSON API.

Endpoints (all JSON; a capture id is a folder name under the captures root):

* ``GET /api/config`` classes, recursion levels, keyboard shortcuts, whether a model is loaded.
* ``GET /api/captures`` every capture with its status, reviewed flag and object count, and progress.
* ``GET /api/captures/{id}/image`` the RGB image.  ``GET /api/captures/{id}/labels`` its labels.
* ``PUT /api/captures/{id}/labels`` ``{"base_revision": n, "doc": {...}}``: checked, then saved
  atomically; 409 if the file moved on past ``n`` (another tab saved), 422 if the document is bad.
* ``POST /api/captures/{id}/views`` ``{"front": [u0, v0, u1, v1], "levels": [...]}``: the next
  level's top and side projections (or the final box), ``views.next_level``.
* ``POST /api/captures/{id}/suggest`` model pre-labels (``views.suggestions``).
* ``POST /api/export`` ``{"format": "yolo" | "coco"}``: writes under ``ROOT/exports/``.
* ``POST /api/import`` ``{"format": ..., "files": {name: text}}``: merges RGB boxes (interchange).

Errors: 400 a bad capture name (a path), 404 no such capture, 409 a stale save, 422 bad input
(corrupt image, missing depth, bad JSON), each with ``detail`` naming the file or field; nothing is
written on an error.
"""

from __future__ import annotations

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
    "next_object": "Tab", "cancel": "Escape",
}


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


def create_app(captures_dir: str | Path, model_dir: str | Path | None = None, keys: dict | None = None,
               classes: list[str] | None = None):
    """The FastAPI app over ``captures_dir``. ``model_dir``: an RCV model for pre-labels (None: the
    shipped model if its classes match, loaded on first use)."""
    from fastapi import Body, FastAPI, HTTPException, Request
    from fastapi.responses import FileResponse, JSONResponse
    from fastapi.staticfiles import StaticFiles

    from goalgrasp_data.label import interchange
    from goalgrasp_data.label.document import check_doc, doc_status, progress
    from goalgrasp_data.label.store import Conflict, Forbidden, LabelStore, NotFound
    from goalgrasp_data.label.views import SceneCache, box_json, final_box, next_level, suggestions
    from goalgrasp_data.rcv.labels import LEVELS
    from goalgrasp_data.synth.catalogue import load_catalogue

    store = LabelStore(captures_dir)
    cache = SceneCache()
    classes = list(classes or load_catalogue().names())
    keys = dict(keys or DEFAULT_KEYS)
    state: dict = {"model": None}
    app = FastAPI(title="gg-data label", docs_url="/api/docs", openapi_url="/api/openapi.json")

    def status_of(e: Exception) -> int:
        if isinstance(e, Forbidden):
            return 400
        if isinstance(e, NotFound):
            return 404
        if isinstance(e, Conflict):
            return 409
        return 422

    @app.exception_handler(GGDataError)
    async def _gg_error(request: Request, e: GGDataError):
        msg = str(e).replace(str(store.root.parent) + "/", "")
        body = {"detail": msg}
        if isinstance(e, Conflict):
            body["current"] = e.current
        return JSONResponse(body, status_code=status_of(e))

    def scene_of(cid: str):
        folder = store.folder(cid)
        try:
            return cache.get(folder)
        except CaptureError as e:
            raise CaptureError(store.rel(e.path), e.problem) from None
        except ValueError as e:
            raise CaptureError(f"{cid}/", str(e)) from None

    def model():
        if state["model"] is None:
            from goalgrasp_data.rcv.detect import RCVModel

            m = RCVModel(model_dir)
            missing = sorted(set(m.classes) - set(classes))
            if missing:
                raise CaptureError(model_dir or "the shipped model", f"model classes {missing} are not label classes")
            state["model"] = m
        return state["model"]

    if model_dir is not None:           # a bad or pickled (legacy) model folder is refused before serving;
        model()                         # its weights load on the first suggestion

    @app.get("/api/config")
    def config():
        return {"classes": classes, "levels": LEVELS, "keys": keys, "root": store.root.name,
                "model": str(model_dir) if model_dir else "shipped RCV model"}

    @app.get("/api/captures")
    def captures():
        docs, bad = store.read_all()
        items = [{"id": cid, "status": doc_status(d), "reviewed": bool(d.get("reviewed")),
                  "objects": len(d.get("objects", []))} for cid, d in docs.items()]
        items += [{"id": cid, "status": "error", "error": msg.replace(str(store.root.parent) + "/", ""),
                   "reviewed": False, "objects": 0} for cid, msg in bad.items()]
        items.sort(key=lambda x: x["id"])
        return {"captures": items, "progress": progress(docs), "unreadable": len(bad)}

    @app.get("/api/captures/{cid}/image")
    def image(cid: str):
        scene, _ = scene_of(cid)                      # refuses a corrupt capture with a 422
        from goalgrasp_data.scene.capture_io import find_rgb

        p = find_rgb(store.folder(cid))
        return FileResponse(p, media_type="image/png" if p.suffix == ".png" else "image/jpeg",
                            headers={"Cache-Control": "no-cache"})

    @app.get("/api/captures/{cid}/labels")
    def get_labels(cid: str):
        scene, T = scene_of(cid)
        doc = store.read(cid)
        return {"doc": doc, "width": scene.camera.width, "height": scene.camera.height, "status": doc_status(doc),
                "boxes": {o["id"]: _box_feedback(scene, T, o) for o in doc["objects"]}}

    def _box_feedback(scene, T, o):
        b = final_box(T, o)
        if b is None:
            return None
        from goalgrasp_data.geometry.transforms import invert_rigid
        from goalgrasp_data.label.views import wireframe_px

        return {"box_table": box_json(b), "wireframe": wireframe_px(b, scene.camera.K, invert_rigid(T))}

    @app.put("/api/captures/{cid}/labels")
    def put_labels(cid: str, body: dict = Body(...)):
        scene, T = scene_of(cid)
        if not isinstance(body, dict) or "doc" not in body or not isinstance(body.get("base_revision"), int):
            raise HTTPException(422, "body must be {\"base_revision\": int, \"doc\": {...}}")
        doc = body["doc"]
        if not isinstance(doc, dict):
            raise HTTPException(422, "doc must be a labels.json object")
        doc = dict(doc)
        doc.pop("revision", None)
        doc.setdefault("schema_version", "1.1.0")
        problems = check_doc(doc, classes, scene.camera.width, scene.camera.height)
        if problems:
            raise HTTPException(422, f"{cid}/labels.json not saved: " + "; ".join(problems[:5]))
        for o in doc["objects"]:                       # the lifted box is derived: recompute it
            b = final_box(T, o)
            if b is None:
                o.pop("box_table", None)
            else:
                o["box_table"] = box_json(b)
        saved = store.write(cid, doc, body["base_revision"])
        return {"doc": saved, "status": doc_status(saved),
                "boxes": {o["id"]: _box_feedback(scene, T, o) for o in saved["objects"]}}

    @app.post("/api/captures/{cid}/views")
    def views(cid: str, body: dict = Body(...)):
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
        out = next_level(scene, T, front, levels)
        out["server_ms"] = round(1000 * (time.perf_counter() - t0), 2)
        return out

    @app.post("/api/captures/{cid}/suggest")
    def suggest(cid: str):
        scene, T = scene_of(cid)
        t0 = time.perf_counter()
        sug = suggestions(scene, T, model())
        for s in sug:
            s["feedback"] = _box_feedback(scene, T, s)
        return {"suggestions": sug, "server_ms": round(1000 * (time.perf_counter() - t0), 1)}

    @app.post("/api/export")
    def export(body: dict = Body(...)):
        fmt = body.get("format")
        docs, bad = store.read_all()
        if bad:
            raise HTTPException(422, "cannot export while labels are unreadable: " + "; ".join(bad.values()))
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out_dir = store.root / "exports"
        out_dir.mkdir(exist_ok=True)
        if fmt == "yolo":
            out = out_dir / f"yolo-{stamp}"
            counts = interchange.export_yolo(store, docs, classes, out, float(body.get("val_fraction", 0.2)))
        elif fmt == "coco":
            out = out_dir / f"coco-{stamp}.json"
            counts = interchange.export_coco(store, docs, classes, out)
        else:
            raise HTTPException(422, f"format must be 'yolo' or 'coco', got {fmt!r}")
        return {"path": store.rel(out), "counts": counts}

    @app.post("/api/import")
    def import_(body: dict = Body(...)):
        fmt, files = body.get("format"), body.get("files")
        if not isinstance(files, dict) or not all(isinstance(v, str) for v in files.values()):
            raise HTTPException(422, "files must be {name: text}")
        ids = store.captures()
        if fmt == "yolo":
            boxes, unmatched = interchange.parse_yolo(files, classes, interchange.image_sizes(store))
        elif fmt == "coco":
            if len(files) != 1:
                raise HTTPException(422, "COCO import takes one JSON file")
            (name, text), = files.items()
            boxes, unmatched = interchange.parse_coco(text, classes, set(ids), name)
        else:
            raise HTTPException(422, f"format must be 'yolo' or 'coco', got {fmt!r}")
        return interchange.apply_import(store, boxes, unmatched)

    app.state.store = store
    app.mount("/", StaticFiles(directory=str(ANNOTATE_DIR), html=True), name="annotate")
    return app


def serve(captures_dir, host: str = "127.0.0.1", port: int = 8765, model_dir=None, keys_file=None, log_level="warning"):
    """Run the app with uvicorn (blocking)."""
    import uvicorn

    app = create_app(captures_dir, model_dir, load_keys(keys_file))
    uvicorn.run(app, host=host, port=port, log_level=log_level)
