"""``gg-data rcv ...``: Recursive Cross-View labels, training, detection and evaluation."""

from __future__ import annotations

import click

from goalgrasp_data.cli._common import (Echo, fail, given_paths, json_option, json_or_out, json_or_out_option,
                                        out_checked, overwrite_option, print_json, scene_dirs, write_json_atomic)
from goalgrasp_data.cli._common import Stages, catalogue_option, profile_option
from goalgrasp_data.cli.plane import TABLE_FROM_CAM_HELP, workspace_option
from goalgrasp_data.errors import GGDataError

MODEL_HELP = "RCV model folder (default: the shipped goalgrasp_data/models/rcv_default)."


@click.group("rcv")
def rcv_group():
    """Recursive Cross-View: 3D boxes from 2D detectors (front RGB, top and side projections).

    \b
    Example:
      gg-data synth --out scenes --scenes 200 --seed 1
      gg-data rcv labels scenes --out labels
      gg-data rcv train labels --out model --epochs 50
    """


CATALOGUE_HELP = ("Category catalogue YAML: its classes, in its order (sorted names), are the model's "
                  "(default: pipelines/categories.yaml, the synthetic one).")


def _catalogue(path):
    from goalgrasp_data.synth.catalogue import DEFAULT_CATALOGUE, load_catalogue

    path = path or DEFAULT_CATALOGUE
    return load_catalogue(path), path


@rcv_group.command("labels")
@click.argument("captures_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Label set folder to write (outside CAPTURES_DIR); an existing one is replaced only if it is an "
                   "unchanged label set this command wrote, or with --overwrite.")
@overwrite_option
@click.option("--catalogue", type=click.Path(dir_okay=False, exists=True), default=None, help=CATALOGUE_HELP)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the train/val split and box jitter.")
@click.option("--val-fraction", type=float, default=0.2, show_default=True,
              help="Share of captures kept for validation (at least one capture always goes to each split).")
@click.option("--include", type=click.Choice(["done", "all"]), default="done", show_default=True,
              help="labels.json images taken: done (marked done in gg-data label), or all (also those not done "
                   "that hold boxes); the same rule as label-export. Every one skipped is named.")
def rcv_labels_cmd(captures_dir, out, overwrite, catalogue, seed, val_fraction, include):
    """Write RCV training labels from a folder of captures (ultralytics layout).

    Every sub-folder of CAPTURES_DIR that is a capture (holds camera.json), whatever its name, is
    used when it has labels: labels.json from `gg-data label`, or gt.json of a synthetic scene
    (labels.json wins where both are). Captures without labels are skipped and counted. The split
    is by capture; neither split is ever empty (one capture alone is refused), and fewer than 10
    labelled captures give a warning.

    One dataset per view under OUT/{front,top,side}/ with data.yaml: front = the RGB image with
    every object's amodal 2D box; top / side = the orthographic projections of each object's
    frustum at each recursion level, with the projected 3D box (oriented in the top view); and
    OUT/classify/, the crop classifier's crops.

    \b
    Example:
      gg-data rcv labels captures --out labels --catalogue my_objects.yaml
    """
    from goalgrasp_data.rcv.labels import labelled_captures, write_label_set

    out_checked(out, command="rcv labels", inputs=[captures_dir, *given_paths(catalogue)], walks=[captures_dir],
                overwrite=overwrite)
    try:
        cat, cat_path = _catalogue(catalogue)
        dirs, unlabelled = labelled_captures(captures_dir)
        m = write_label_set(dirs + unlabelled, out, cat.names(), seed=seed, val_fraction=val_fraction, catalogue=cat,
                            catalogue_file=cat_path, overwrite=overwrite, inputs=[captures_dir], include=include)
    except (GGDataError, ValueError) as e:
        fail(e)
    if unlabelled:
        names = ", ".join(p.name for p in unlabelled[:5]) + (", ..." if len(unlabelled) > 5 else "")
        Echo.err(f"note: skipped {len(unlabelled)} capture(s) without labels.json or gt.json: {names}")
    for w in m["warnings"]:
        Echo.err(f"warning: {w}")
    Echo()(f"wrote label set {out} from {m['scenes']} captures ({m['splits']['train']} train / "
           f"{m['splits']['val']} val): " + ", ".join(f"{v} {c['train']} train / {c['val']} val"
                                                      for v, c in sorted(m["images"].items())))


@rcv_group.command("train")
@click.argument("labels_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Model folder to write; an existing one is replaced only if it is an unchanged model this "
                   "command wrote, or with --overwrite.")
@overwrite_option
@click.option("--from", "from_model", default=None, metavar="MODEL",
              help="Fine-tune from this model folder (one `rcv train` wrote, or `shipped` for the shipped "
                   "goalgrasp_data/models/rcv_default): every tensor that fits is loaded (backbone, neck), heads "
                   "for another class count start fresh. Default: train from scratch.")
@click.option("--catalogue", type=click.Path(dir_okay=False, exists=True), default=None,
              help=CATALOGUE_HELP + " The label set must have been written with the same one.")
@click.option("--epochs", type=click.IntRange(min=1), default=50, show_default=True, help="Training epochs per detector.")
@click.option("--imgsz", type=click.IntRange(min=32), default=None,
              help="One image size for every detector (default: 320 front, 256 top/side; the crop classifier "
                   "keeps its 96 px crops).")
@click.option("--device", default="cpu", show_default=True, help="Torch device: cpu, or a CUDA device index such as 0.")
@click.option("--seed", type=int, default=0, show_default=True, help="Training seed.")
@click.option("--batch", type=click.IntRange(min=1), default=16, show_default=True, help="Batch size.")
def rcv_train_cmd(labels_dir, out, overwrite, from_model, catalogue, epochs, imgsz, device, seed, batch):
    """Train the per-view YOLO detectors (from model yamls, offline) on a label set, and the crop
    classifier of the front boxes when the label set holds its crops; from scratch, or
    fine-tuned from a model with --from.

    Writes OUT/front.npz, OUT/top.npz (oriented boxes), OUT/side.npz, OUT/classify.npz (tensors
    only: loading them runs no code) and OUT/manifest.json (views, classes, the catalogue's
    record, image sizes, data hash, metrics, the weights' architecture and sha256, and under
    `from` the model it started from). ultralytics' run folders stay inside OUT's temporary
    folder and are deleted; nothing is written elsewhere.

    \b
    Example:
      gg-data rcv train labels --out model --epochs 50
      gg-data rcv train labels --out my_model --from shipped --catalogue my_objects.yaml --epochs 30
    """
    from goalgrasp_data.rcv.train import train_rcv

    out_checked(out, command="rcv train", inputs=[labels_dir, *given_paths(from_model, catalogue)], walks=[labels_dir],
                overwrite=overwrite)
    try:
        cat, cat_path = _catalogue(catalogue)
        m = train_rcv(labels_dir, out, epochs=epochs, imgsz=imgsz, device=device, seed=seed, batch=batch,
                      catalogue=cat, catalogue_file=cat_path, from_model=from_model, overwrite=overwrite)
    except (GGDataError, ValueError) as e:
        fail(e)
    Echo()(f"wrote {out}: " + ", ".join(
        f"{v} top-1 {m['metrics'][v].get('metrics/accuracy_top1', 0):.3f}" if v == "classify"
        else f"{v} mAP50 {m['metrics'][v].get('metrics/mAP50(B)', 0):.3f}" for v in m["views"]))


@rcv_group.command("convert-model")
@click.argument("model_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="New model folder to write.")
@overwrite_option
@click.option("--i-trust-this-model", "trusted", is_flag=True,
              help="Confirm that the folder comes from a source you trust (needed without a terminal to ask).")
def rcv_convert_cmd(model_dir, out, overwrite, trusted):
    """Convert a model folder of pickled ultralytics checkpoints (front.pt, top.pt, side.pt,
    classify.pt) into tensors-only weights (front.npz ...), the only format `rcv detect`,
    `build-dataset`, `grasps` and `label` load.

    WARNING: this unpickles the .pt files, and unpickling runs any code hidden in them. Run it
    only on a folder from a source you trust; the converted folder is then safe to load and share.

    \b
    Example:
      gg-data rcv convert-model old_model --out model
    """
    import sys

    from goalgrasp_data.rcv.weights import convert_model_folder

    out_checked(out, command="rcv convert-model", inputs=[model_dir], overwrite=overwrite)
    Echo.err(f"WARNING: converting {model_dir} unpickles its .pt files; a malicious file runs its code now.")
    if not trusted:
        if not sys.stdin.isatty():
            fail(GGDataError("refusing to unpickle without confirmation: pass --i-trust-this-model "
                             "if the folder comes from a source you trust"))
        if not click.confirm(f"Do you trust the source of {model_dir}?", default=False, err=True):
            fail(GGDataError("not converted"))
    try:
        m = convert_model_folder(model_dir, out, overwrite=overwrite)
    except (GGDataError, ValueError) as e:
        fail(e)
    Echo()(f"wrote {out}: " + ", ".join(f"{v}.npz" for v in m["weights"]) + " and manifest.json")


@rcv_group.command("detect")
@click.argument("capture", type=click.Path(file_okay=False, exists=True))
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True), default=None, help=MODEL_HELP)
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="boxes.json to write.")
@overwrite_option
@click.option("--conf", type=float, default=None, help="Front-view detection threshold (default: the model's).")
@click.option("--table-from-cam", "table_file", type=click.Path(dir_okay=False, exists=True), default=None,
              help=TABLE_FROM_CAM_HELP)
@workspace_option
@catalogue_option
@json_option
@profile_option
def rcv_detect_cmd(capture, model_dir, out, overwrite, conf, table_file, workspace, catalogue_file, as_json, profile):
    """3D boxes of the objects in one capture (recursive cross-view inference).

    The model must fit the catalogue (--catalogue): the one recorded in its folder at training,
    or (a model without that record) one holding all its classes. A class's box_size_m range in
    the catalogue replaces its training labels' sizes in the class vote.

    \b
    Example:
      gg-data rcv detect scenes/scene_000003 --out boxes.json
      gg-data rcv detect captures/desk --workspace table_only.json --out boxes.json
      gg-data rcv detect captures/desk --model my_model --catalogue my_objects.yaml --out boxes.json
    """
    stages = Stages(profile)
    with stages("imports of the command"):
        from goalgrasp_data.rcv.detect import RCVModel, detections_to_json
        from goalgrasp_data.rcv.workspace import detect_in_workspace
        from goalgrasp_data.scene.workspace import resolve_workspace
        from goalgrasp_data.scene.capture_io import read_capture
        from goalgrasp_data.scene.plane_view import with_given_table
        from goalgrasp_data.scene.points import table_from_cam_of
        from goalgrasp_data.synth.catalogue import load_catalogue

    out_checked(out, command="rcv detect", kind="file", overwrite=overwrite,
                inputs=[capture, *given_paths(model_dir, table_file, workspace, catalogue_file)])
    timings = {} if profile else None
    try:
        with stages("read the capture, table plane"):
            scene = with_given_table(read_capture(capture), table_file)
            T = table_from_cam_of(scene)
        with stages("open the model, catalogue"):
            model = RCVModel(model_dir)
            model.use_catalogue(load_catalogue(catalogue_file))
        ws = resolve_workspace(scene, workspace)
        if profile:
            with stages("load the networks (ONNX Runtime sessions)"):
                for v in model.views:
                    model._model(v)
        with stages("detect"):
            dets, _ = detect_in_workspace(scene, model, T, ws, conf=conf, timings=timings)
        for k, v in sorted((timings or {}).items()):
            if isinstance(v, (int, float)):
                stages.add(k, v)
    except (GGDataError, ValueError) as e:
        fail(e)
    with stages("write"):
        data = detections_to_json(dets, T)
        data["workspace"] = None if ws is None else ws.to_record()
        write_json_atomic(out, data)
    stages.report()
    if as_json:
        print_json(data)
    echo = Echo(as_json)
    if not dets:
        echo("no objects detected in the front view")
    for o in data["objects"]:
        size = "x".join(f"{x:.3f}" for x in o["box_table"]["size"]) if "box_table" in o else "-"
        echo(f"{o['id']:>3} {o['category']:<15} conf {o['confidence']:.2f} box {size} m  ({o['stop']})")
    if dets:
        from goalgrasp_data.rcv.detect import kept_summary

        echo(f"{kept_summary(dets)}; wrote {out}")


def _fmt(x):
    return f"{x:.3f}" if x is not None else "-"


@rcv_group.command("eval")
@click.argument("scenes_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True), default=None, help=MODEL_HELP)
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Write the results (bins, per-class AP, per-object matches) as JSON here.")
@overwrite_option
@json_or_out_option
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Only the first N scenes.")
def rcv_eval_cmd(scenes_dir, model_dir, out, overwrite, json_arg, limit):
    """RCV against ground truth on synthetic scenes: oriented 3D IoU, AP@0.25 / AP@0.5 per class,
    split by visible fraction, with the visible-points box as the baseline.

    \b
    Example:
      gg-data synth --out heldout --scenes 40 --seed 999
      gg-data rcv eval heldout --out rcv_eval.json
    """
    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.rcv.evaluate import evaluate_rcv

    out, as_json = json_or_out(json_arg, out)
    out_checked(out, command="rcv eval", kind="file", overwrite=overwrite,
                inputs=[scenes_dir, *given_paths(model_dir)])
    dirs = scene_dirs(scenes_dir, limit)
    try:
        res = evaluate_rcv(dirs, RCVModel(model_dir))
    except (GGDataError, ValueError) as e:
        fail(e)
    if out:
        write_json_atomic(out, res)
    if as_json:
        print_json(res)
    echo = Echo(as_json)
    echo(f"{'objects':<18}{'n':>5}{'RCV IoU':>10}{'visible-box IoU':>17}{'AP@0.25':>9}{'AP@0.5':>8}")
    for k, v in res["bins"].items():
        echo(f"{k:<18}{v['objects']:>5}{_fmt(v['rcv_mean_iou']):>10}{_fmt(v['baseline_mean_iou']):>17}"
             f"{_fmt(v['AP25']):>9}{_fmt(v['AP50']):>8}")
    echo(f"mAP@0.25 {_fmt(res['mAP25'])}  mAP@0.5 {_fmt(res['mAP50'])}")
