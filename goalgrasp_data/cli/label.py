"""``gg-data label``, ``label-export`` and ``label-import``: the labelling tool and its files."""

from __future__ import annotations

import click

from goalgrasp_data.cli._common import Echo, catalogue_option, fail, given_paths, out_checked, overwrite_option
from goalgrasp_data.errors import GGDataError


@click.command("label")
@click.argument("captures_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="RCV model folder for pre-labels (default: the shipped model). Loaded once, at start.")
@click.option("--port", type=click.IntRange(1, 65535), default=8765, show_default=True, help="Port to serve on.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to bind. The default serves this machine only; 0.0.0.0 exposes the labels to the network.")
@click.option("--allow-host", "allow_hosts", multiple=True, metavar="NAME",
              help="Another host name the page may be opened at (besides 127.0.0.1, localhost, [::1] and --host); "
                   "repeatable. Requests naming any other host are refused (DNS rebinding).")
@click.option("--keys", "keys_file", type=click.Path(dir_okay=False, exists=True), default=None,
              help="YAML 'action: key' overriding the keyboard shortcuts (see docs/labelling.md).")
@click.option("--max-body-mb", type=click.FloatRange(0.01, 4096), default=16.0, show_default=True,
              help="Largest request body (a save, an import) in MB; larger ones get HTTP 413.")
@click.option("--max-objects", type=click.IntRange(1, 10 ** 6), default=500, show_default=True,
              help="Most objects one image may hold; a save or import beyond gets HTTP 413.")
@click.option("--model-threads", type=click.IntRange(0, 256), default=1, show_default=True,
              help="torch threads of the model thread (0: torch's default). 1 is fastest on a busy 2-core machine.")
@catalogue_option
def label_cmd(captures_dir, model_dir, port, host, allow_hosts, keys_file, max_body_mb, max_objects, model_threads,
              catalogue_file):
    """Label 2D boxes in the browser: RGB image, then the top and side projections of each box's
    frustum, level by level (the paper's Sec. IV). Writes CAPTURE/labels.json, which
    `gg-data rcv labels` turns into RCV training sets.

    \b
    Example:
      gg-data label captures/            # then open http://127.0.0.1:8765
      gg-data label captures/ --catalogue my_objects.yaml    # your own classes
      gg-data rcv labels captures/ --out labels && gg-data rcv train labels --out model

    The class picker lists the catalogue's classes (--catalogue); pre-labels need a model whose
    classes are all among them.
    """
    from goalgrasp_data.label.app import create_app, load_keys
    from goalgrasp_data.synth.catalogue import load_catalogue

    try:
        classes = load_catalogue(catalogue_file).names()
        app = create_app(captures_dir, model_dir, load_keys(keys_file), classes, host=host, allow_hosts=allow_hosts,
                         max_body_bytes=int(max_body_mb * 1e6), max_objects=max_objects, preload_model=True,
                         model_threads=model_threads, prefetch=True)
    except GGDataError as e:
        fail(e)
    import uvicorn

    shown = f"[{host}]" if ":" in host else ("127.0.0.1" if host in ("0.0.0.0", "::") else host)
    Echo()(f"labelling {captures_dir}: open http://{shown}:{port}  (Ctrl-C to stop; the model loads in the background)")
    uvicorn.run(app, host=host, port=port, log_level="warning")


@click.command("label-export")
@click.argument("captures_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--format", "fmt", type=click.Choice(["yolo", "coco"]), required=True, help="Format to write.")
@click.option("--out", "out", required=True, type=click.Path(),
              help="Folder (yolo) or .json file (coco) to write, outside CAPTURES_DIR; an existing folder is replaced "
                   "only if it is an unchanged export of this command, or with --overwrite.")
@click.option("--val-fraction", type=click.FloatRange(0, 1), default=0.2, show_default=True,
              help="YOLO: share of images in val (by name hash).")
@click.option("--include", type=click.Choice(["done", "all"]), default="done", show_default=True,
              help="done: the images marked done (key r); all: also images with boxes that are not done yet.")
@overwrite_option
@catalogue_option
def label_export_cmd(captures_dir, fmt, out, val_fraction, include, overwrite, catalogue_file):
    """Export the RGB labels as a YOLO dataset (ultralytics data.yaml layout) or a COCO file.
    Both take the same images as `gg-data rcv labels` and the page: those marked done, unless
    --include all. Every image skipped is named with the reason (not done, cannot be read); the
    others are exported.

    \b
    Example:
      gg-data label-export captures/ --format yolo --out rgb_yolo
      gg-data label-export captures/ --format coco --out rgb.json
    """
    from pathlib import Path

    from goalgrasp_data.label import interchange
    from goalgrasp_data.label.document import select_docs
    from goalgrasp_data.label.store import LabelStore
    from goalgrasp_data.synth.catalogue import load_catalogue

    kind = "dir" if fmt == "yolo" else "file"
    out_checked(out, command="label-export", inputs=[captures_dir, *given_paths(catalogue_file)], walks=[captures_dir],
                overwrite=overwrite, kind=kind)
    try:
        store = LabelStore(captures_dir)
        if not store.captures():
            raise GGDataError(f"{captures_dir}: no captures (sub-folders with camera.json) to export; "
                              "give the folder that holds the capture folders")
        docs, bad = store.read_all()
        classes = load_catalogue(catalogue_file).names()
        all_docs = docs
        docs, not_taken, notes = select_docs(docs, include)
        if fmt == "yolo":
            c = interchange.export_yolo(store, docs, classes, out, val_fraction, overwrite=overwrite,
                                        inputs=[captures_dir])
            msg = f"wrote {out}: {c['train']} train / {c['val']} val images, {c['objects']} boxes"
        else:
            c = interchange.export_coco(store, docs, classes, Path(out), overwrite=overwrite, inputs=[captures_dir])
            msg = f"wrote {out}: {c['images']} images, {c['objects']} boxes"
        for cid, why in sorted({**bad, **c["skipped"]}.items()):
            Echo.err(f"warning: skipped {cid}: {why}")
        never = [cid for cid in not_taken if not all_docs[cid].get("objects") and not all_docs[cid].get("revision")]
        for cid, why in not_taken.items():           # the same definition as `rcv labels` and the page
            if cid not in never:
                Echo.err(f"note: skipped {cid}: {why}")
        if never:
            Echo.err(f"note: {len(never)} image(s) not labelled yet, left out: {', '.join(never[:10])}"
                     + (", ..." if len(never) > 10 else ""))
        Echo()(msg + ("" if include == "all" else " (images marked done; --include all for the rest)"))
    except GGDataError as e:
        fail(e)


@click.command("label-import")
@click.argument("captures_dir", type=click.Path(file_okay=False, exists=True))
@click.argument("source", type=click.Path(exists=True))
@click.option("--format", "fmt", type=click.Choice(["yolo", "coco"]), required=True,
              help="yolo: a folder with data.yaml and labels/*.txt; coco: a .json file.")
@catalogue_option
def label_import_cmd(captures_dir, source, fmt, catalogue_file):
    """Bring in RGB boxes labelled elsewhere (CVAT, Label Studio, X-AnyLabeling): YOLO or COCO.
    Images match captures by name (<capture>.png or <capture>/rgb.png); boxes already on an image
    (same class, IoU >= 0.7) are skipped; the rest are added without cross-view levels.

    \b
    Example:
      gg-data label-import captures/ cvat_export/ --format yolo
    """
    from pathlib import Path

    from goalgrasp_data.label import interchange
    from goalgrasp_data.label.store import LabelStore
    from goalgrasp_data.synth.catalogue import load_catalogue

    try:
        store = LabelStore(captures_dir)
        classes = load_catalogue(catalogue_file).names()
        if fmt == "yolo":
            if not Path(source).is_dir():
                raise GGDataError(f"{source}: a YOLO import is a folder with data.yaml and labels/")
            boxes, unmatched = interchange.parse_yolo(interchange.read_yolo_folder(Path(source)), classes,
                                                      interchange.image_sizes(store))
        else:
            text = interchange.read_coco_file(Path(source))
            boxes, unmatched = interchange.parse_coco(text, classes, set(store.captures()), source)
        r = interchange.apply_import(store, boxes, unmatched)
    except GGDataError as e:
        fail(e)
    for cid, why in r.get("refused", {}).items():      # a linked capture folder, an unreadable camera.json
        Echo.err(f"warning: left out {cid}: {why}")
    Echo()(f"added {r['added']} boxes to {r['images']} images, skipped {r['skipped']} already there"
                + (f"; no capture for {len(r['unmatched'])} files: {', '.join(r['unmatched'][:5])}"
                   if r["unmatched"] else ""))
