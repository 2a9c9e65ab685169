"""The ``gg-data`` command line. Bodies stay short: parse, call the core, print or write.

Heavy libraries (open3d, trimesh) are imported inside the commands so ``gg-data --help`` is instant.
"""

from __future__ import annotations

import json
import sys

import click

from goalgrasp_data import __version__
from goalgrasp_data.errors import GGDataError


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="gg-data")
def main():
    """goalgrasp-data: target-oriented 6-DoF grasp data for your own objects, no grasp labels.

    \b
    Pipeline: capture (or synth) -> label 2D boxes -> train RCV -> build-dataset -> review.
    Start with built-in synthetic scenes:
      gg-data synth --out scenes --scenes 20 --seed 0
      gg-data info-scenes scenes
    """


def _fail(e: Exception):
    click.echo(f"error: {e}", err=True)
    sys.exit(2)


@main.command("synth")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Folder to write scene_NNNNNN/ capture folders into.")
@click.option("--scenes", type=click.IntRange(min=0), required=True, help="Number of scenes (indices 0..N-1).")
@click.option("--seed", type=int, default=0, show_default=True, help="Dataset seed; scene i depends only on (seed, i).")
@click.option("--mix", default="single=0.3,multi=0.4,occluded=0.3", show_default=True,
              help="Scene types and weights: single (1 object), multi (2-8), occluded (a target about half hidden).")
@click.option("--catalogue", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Category catalogue YAML (default: pipelines/categories.yaml).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def synth_cmd(out, scenes, seed, mix, catalogue, quiet):
    """Render synthetic tabletop RGB-D scenes with ground truth.

    Each scene is a capture folder (rgb.png, depth.png in mm, camera.json, mask.png, gt.json,
    meshes/). Rerunning the same command resumes an interrupted run; on a complete folder it
    does nothing.

    \b
    Example:
      gg-data synth --out scenes --scenes 100 --seed 7 --mix single=0.3,multi=0.4,occluded=0.3
    """
    from goalgrasp_data.synth.runner import parse_mix, run_synth

    try:
        rep = run_synth(out, scenes, seed, parse_mix(mix), catalogue, progress=not quiet)
    except GGDataError as e:
        _fail(e)
    if not rep.written and not rep.failed:
        click.echo(f"nothing to do: all {scenes} scenes are already in {out}")
    else:
        click.echo(f"wrote {len(rep.written)} scenes to {out} ({len(rep.skipped)} were already there)")
    for i, why in sorted(rep.failed.items()):
        click.echo(f"scene {i} failed: {why}", err=True)


@main.command("info-scenes")
@click.argument("folder", type=click.Path(file_okay=False, exists=True))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def info_scenes_cmd(folder, as_json):
    """Summarise a folder of synthetic scenes: counts per scene type and category, visibility.

    \b
    Example:
      gg-data info-scenes scenes
    """
    from goalgrasp_data.synth.runner import summarise_scenes

    try:
        s = summarise_scenes(folder)
    except GGDataError as e:
        _fail(e)
    if as_json:
        click.echo(json.dumps(s, indent=1))
        return
    click.echo(f"{s['scenes']} scenes, {s['objects']} objects in {s['folder']}")
    click.echo("scene types: " + ", ".join(f"{k} {v}" for k, v in sorted(s["per_mix"].items())))
    click.echo("categories:  " + ", ".join(f"{k} {v}" for k, v in s["per_category"].items()))
    mv = {k: (f"{v:.2f}" if v is not None else "-") for k, v in s["mean_visible_fraction"].items()}
    click.echo(f"mean visible fraction: single {mv['single']}, multi {mv['multi']}, "
               f"occluded targets {mv['occluded_target']}")
    if s["failed"]:
        click.echo(f"failed scenes: {len(s['failed'])} (see synth.json)")


@main.command("grasps")
@click.argument("scene_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--boxes", type=click.Choice(["rcv", "gt", "visible"]), default="rcv", show_default=True,
              help="Box source: RCV (the shipped model unless --model), ground truth, or the box around "
                   "each object's visible points.")
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="RCV model folder for --boxes rcv (default: the shipped one).")
@click.option("--target", default=None, help="Mode 2: only this category (or object id); default all objects.")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="Output .npz file.")
@click.option("--seed", type=int, default=0, show_default=True, help="Sampling seed.")
@click.option("--config", "config", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Grasp pipeline YAML (gripper, grasp sections); default pipelines/grasp.yaml.")
def grasps_cmd(scene_dir, boxes, model_dir, target, out, seed, config):
    """Dense heuristic grasps for the objects of one capture (paper Alg. 2).

    Writes an .npz with poses (N,4,4, camera frame: columns X approach, Y closing, Z; translation
    the grasp point), width, depth, score (M x confidence), stability (M), d1, d2, object_id,
    filter_bits (0 = passed Eq. 2-5) and kind, plus the per-object boxes. Prints a summary.

    \b
    Example:
      gg-data grasps scenes/scene_000003 --out grasps.npz
      gg-data grasps scenes/scene_000003 --boxes gt --target mug --out mug.npz
    """
    from goalgrasp_data.grasp.io import load_grasp_config, write_grasps_npz
    from goalgrasp_data.grasp.scene import scene_grasps
    from goalgrasp_data.grasp.sources import objects_from_scene
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.synth.catalogue import load_catalogue

    try:
        gripper, cfg = load_grasp_config(config)
        scene = read_capture(scene_dir)
        objects, table_from_cam, skipped = objects_from_scene(scene, boxes, model_dir)
        res = scene_grasps(objects, table_from_cam, load_catalogue(), gripper, cfg, seed=seed, target=target)
        write_grasps_npz(out, res, scene.camera, boxes)
    except (GGDataError, ValueError) as e:
        _fail(e)
    click.echo(f"{'id':>3} {'category':<15} {'candidates':>10} {'surviving':>9} {'best score':>10}")
    for j, o in enumerate(res.objects):
        g = res.of(j)
        ok = g.extra["filter_bits"] == 0
        best = f"{g.extra['score'][ok].max():.3f}" if ok.any() else "-"
        click.echo(f"{o.object_id:>3} {o.category:<15} {len(g):>10} {int(ok.sum()):>9} {best:>10}")
    for oid, why in sorted(skipped.items()):
        click.echo(f"{oid:>3} no {boxes} box: {why}")
    click.echo(f"wrote {len(res.grasps)} grasps ({int(res.survivors.sum())} surviving) to {out}")


@main.command("eval-grasps")
@click.argument("scenes_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--boxes", type=click.Choice(["gt", "visible", "rcv"]), default="gt", show_default=True,
              help="Box source for our grasps (rcv: the shipped model).")
@click.option("--grasps", "grasps_dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="Score another detector instead: a folder of <scene_name>.npy (GraspNet 17-float rows) "
                   "or <scene_name>.npz (poses + widths), camera frame.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None, help="Write the results here.")
@click.option("--limit", type=int, default=None, help="Only the first N scenes.")
@click.option("--config", "config", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Grasp pipeline YAML (default pipelines/grasp.yaml).")
def eval_grasps_cmd(scenes_dir, boxes, grasps_dir, json_out, limit, config):
    """Score grasps on synthetic scenes with the paper's Table I protocol.

    Top-5 grasps per object, mean of M x beta, with beta the analytic success on the true meshes
    (collision-free, two-sided contact, force closure at mu = 0.4). Split single / multi /
    occluded; success shares per shape class and category.

    \b
    Example:
      gg-data synth --out scenes --scenes 30 --seed 1
      gg-data eval-grasps scenes --boxes gt --json eval.json
    """
    from pathlib import Path

    from tqdm import tqdm

    from goalgrasp_data.grasp.evaluate import aggregate, evaluate_scene, records_to_json
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.synth.catalogue import load_catalogue

    dirs = sorted(p for p in Path(scenes_dir).glob("scene_*") if p.is_dir())[:limit]
    if not dirs:
        _fail(GGDataError(f"{scenes_dir}: no scene_* folders"))
    try:
        gripper, cfg = load_grasp_config(config)
        catalogue = load_catalogue()
    except GGDataError as e:
        _fail(e)
    records, extras, failed = [], [], {}
    for d in tqdm(dirs, desc="eval", unit="scene"):
        ext = None
        if grasps_dir:
            cands = [Path(grasps_dir) / f"{d.name}{s}" for s in (".npy", ".npz")]
            ext = next((c for c in cands if c.is_file()), cands[0])
        try:
            r, e = evaluate_scene(d, catalogue, gripper, cfg, boxes, ext)
            records += r
            extras.append(e)
        except (GGDataError, ValueError) as err:
            failed[d.name] = str(err)
    summary = aggregate(records, extras)
    summary.update(scenes=len(dirs) - len(failed), failed=failed, boxes=boxes if not grasps_dir else "external")
    click.echo(f"{'split':<18}{'objects':>8}{'top-5 M x beta':>16}{'top-5 success':>15}   paper")
    paper = summary["paper_table_1"]
    for k in ("overall", "single", "multi", "occluded", "occluded_targets", "graspable_objects"):
        v = summary[k]
        fmt = lambda x: f"{x:.3f}" if x is not None else "-"  # noqa: E731
        ref = paper.get("mean" if k == "overall" else k)
        click.echo(f"{k:<18}{v['objects']:>8}{fmt(v['top5_m_beta']):>16}{fmt(v['top5_success']):>15}   "
                   f"{ref if ref is not None else ''}")
    click.echo("success share of surviving grasps per shape class: " + ", ".join(
        f"{k} {v['success_share']:.2f}" for k, v in summary["per_shape_class"].items()))
    for name, why in failed.items():
        click.echo(f"{name} failed: {why}", err=True)
    if json_out:
        import os
        tmp = Path(json_out).with_name(f".{Path(json_out).name}.partial")
        tmp.write_text(json.dumps({"summary": summary, "objects": records_to_json(records)}, indent=1))
        os.replace(tmp, json_out)


@main.group("rcv")
def rcv_group():
    """Recursive Cross-View: 3D boxes from 2D detectors (front RGB, top and side projections).

    \b
    Example:
      gg-data synth --out scenes --scenes 200 --seed 1
      gg-data rcv labels scenes --out labels
      gg-data rcv train labels --out model --epochs 50
    """


@rcv_group.command("labels")
@click.argument("scenes_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Label set folder to write.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the train/val split and box jitter.")
@click.option("--val-fraction", type=float, default=0.2, show_default=True, help="Share of scenes kept for validation.")
def rcv_labels_cmd(scenes_dir, out, seed, val_fraction):
    """Write RCV training labels from synthetic scenes' ground truth (ultralytics layout).

    One dataset per view under OUT/{front,top,side}/ with data.yaml: front = the RGB image with
    every object's amodal 2D box; top / side = the orthographic projections of each object's
    frustum at each recursion level, with the projected 3D box (oriented in the top view).

    \b
    Example:
      gg-data rcv labels scenes --out labels
    """
    from pathlib import Path

    from goalgrasp_data.rcv.labels import write_label_set
    from goalgrasp_data.synth.catalogue import load_catalogue

    dirs = sorted(p for p in Path(scenes_dir).glob("scene_*") if p.is_dir())
    if not dirs:
        _fail(GGDataError(f"{scenes_dir}: no scene_* folders; run `gg-data synth --out {scenes_dir}` first"))
    try:
        m = write_label_set(dirs, out, load_catalogue().names(), seed=seed, val_fraction=val_fraction)
    except (GGDataError, ValueError) as e:
        _fail(e)
    click.echo(f"wrote label set {out}: " + ", ".join(f"{v} {c['train']} train / {c['val']} val"
                                                     for v, c in sorted(m["images"].items())))


@rcv_group.command("train")
@click.argument("labels_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Model folder to write.")
@click.option("--epochs", type=click.IntRange(min=1), default=50, show_default=True)
@click.option("--imgsz", type=click.IntRange(min=32), default=None, help="One image size for every detector (default: 320 front, 256 top/side; the crop classifier keeps its 96 px crops).")
@click.option("--device", default="cpu", show_default=True, help="cpu, or a CUDA device index such as 0.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--batch", type=click.IntRange(min=1), default=16, show_default=True)
def rcv_train_cmd(labels_dir, out, epochs, imgsz, device, seed, batch):
    """Train the per-view YOLO detectors (from model yamls, offline) on a label set, and the crop
    classifier of the front boxes when the label set holds its crops.

    Writes OUT/front.pt, OUT/top.pt (oriented boxes), OUT/side.pt, OUT/classify.pt and
    OUT/manifest.json (views, classes, image sizes, data hash, metrics).

    \b
    Example:
      gg-data rcv train labels --out model --epochs 50
    """
    from goalgrasp_data.rcv.train import train_rcv

    try:
        m = train_rcv(labels_dir, out, epochs=epochs, imgsz=imgsz, device=device, seed=seed, batch=batch)
    except (GGDataError, ValueError) as e:
        _fail(e)
    click.echo(f"wrote {out}: " + ", ".join(
        f"{v} top-1 {m['metrics'][v].get('metrics/accuracy_top1', 0):.3f}" if v == "classify"
        else f"{v} mAP50 {m['metrics'][v].get('metrics/mAP50(B)', 0):.3f}" for v in m["views"]))


@rcv_group.command("detect")
@click.argument("capture", type=click.Path(file_okay=False, exists=True))
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="Model folder (default: the shipped goalgrasp_data/models/rcv_default).")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="boxes.json to write.")
@click.option("--conf", type=float, default=None, help="Front-view detection threshold (default: the model's).")
def rcv_detect_cmd(capture, model_dir, out, conf):
    """3D boxes of the objects in one capture (recursive cross-view inference).

    \b
    Example:
      gg-data rcv detect scenes/scene_000003 --out boxes.json
    """
    import os
    from pathlib import Path

    from goalgrasp_data.grasp.sources import table_from_cam_of
    from goalgrasp_data.rcv.detect import RCVModel, detect_scene, detections_to_json
    from goalgrasp_data.scene.capture_io import read_capture

    try:
        model = RCVModel(model_dir)
        scene = read_capture(capture)
        T = table_from_cam_of(scene)
        dets = detect_scene(scene, model, T, conf=conf)
    except (GGDataError, ValueError) as e:
        _fail(e)
    data = detections_to_json(dets, T)
    tmp = Path(out).with_name(f".{Path(out).name}.partial")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, out)
    if not dets:
        click.echo("no objects detected in the front view")
    for o in data["objects"]:
        size = "x".join(f"{x:.3f}" for x in o["box_table"]["size"]) if "box_table" in o else "-"
        click.echo(f"{o['id']:>3} {o['category']:<15} conf {o['confidence']:.2f} box {size} m  ({o['stop']})")


@rcv_group.command("eval")
@click.argument("scenes_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True), default=None)
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None)
@click.option("--limit", type=int, default=None, help="Only the first N scenes.")
def rcv_eval_cmd(scenes_dir, model_dir, json_out, limit):
    """RCV against ground truth on synthetic scenes: oriented 3D IoU, AP@0.25 / AP@0.5 per class,
    split by visible fraction, with the visible-points box as the baseline.

    \b
    Example:
      gg-data synth --out heldout --scenes 40 --seed 999
      gg-data rcv eval heldout --json rcv_eval.json
    """
    from pathlib import Path

    from goalgrasp_data.rcv.detect import RCVModel
    from goalgrasp_data.rcv.evaluate import evaluate_rcv

    dirs = sorted(p for p in Path(scenes_dir).glob("scene_*") if p.is_dir())[:limit]
    if not dirs:
        _fail(GGDataError(f"{scenes_dir}: no scene_* folders"))
    try:
        res = evaluate_rcv(dirs, RCVModel(model_dir))
    except (GGDataError, ValueError) as e:
        _fail(e)
    fmt = lambda x: f"{x:.3f}" if x is not None else "-"  # noqa: E731
    click.echo(f"{'objects':<18}{'n':>5}{'RCV IoU':>10}{'visible-box IoU':>17}{'AP@0.25':>9}{'AP@0.5':>8}")
    for k, v in res["bins"].items():
        click.echo(f"{k:<18}{v['objects']:>5}{fmt(v['rcv_mean_iou']):>10}{fmt(v['baseline_mean_iou']):>17}"
                   f"{fmt(v['AP25']):>9}{fmt(v['AP50']):>8}")
    click.echo(f"mAP@0.25 {fmt(res['mAP25'])}  mAP@0.5 {fmt(res['mAP50'])}")
    if json_out:
        Path(json_out).write_text(json.dumps(res, indent=1))


# -- dataset ---------------------------------------------------------------------------------------
@main.command("build-dataset")
@click.option("--pipeline", "pipeline", required=True,
              help="Pipeline YAML (or a shipped name: smoke, tabletop-1000).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Dataset folder to write (or resume).")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes (local) or CPUs (ray).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: a process pool on this machine; ray: Ray tasks (pip install 'goalgrasp-data[ray]').")
@click.option("--ray-address", default=None, help="Connect to this Ray cluster instead of starting a local one.")
@click.option("--limit", type=click.IntRange(min=0), default=None, help="Build at most N missing scenes, then stop.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def build_dataset_cmd(pipeline, out, workers, executor, ray_address, limit, quiet):
    """Build the HDF5 dataset of a pipeline: scenes, 3D boxes and dense grasp labels.

    Rerunning the same command after an interruption (even kill -9) resumes and ends with
    the arrays an uninterrupted run writes. Scenes that fail are recorded and skipped.

    \b
    Example:
      gg-data build-dataset --pipeline smoke --out smoke_ds
      gg-data build-dataset --pipeline pipelines/tabletop-1000.yaml --out tabletop-1000 --workers 2
    """
    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.runner import build_dataset

    try:
        p = load_pipeline(pipeline)
        rep = build_dataset(p, out, workers=workers, executor=executor, limit=limit, progress=not quiet,
                            ray_address=ray_address)
    except GGDataError as e:
        _fail(e)
    click.echo(f"{out}: built {len(rep.built)} scenes, {len(rep.failed)} failed, {rep.already} already there, "
               f"of {rep.planned} ({rep.seconds:.1f} s)")
    for sid, why in sorted(rep.failed.items()):
        click.echo(f"  failed {sid}: {why}")


@main.command("validate")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True))
def validate_cmd(dataset):
    """Check a dataset: manifest and shards agree, every dataset has the layout's dtype and
    shape, rotations are orthonormal, widths within the stroke, CSR offsets consistent, no
    NaN, content hashes unchanged. Exit status 1 when a problem is found.

    \b
    Example:
      gg-data validate smoke_ds
    """
    from goalgrasp_data.dataset.reader import validate_dataset

    try:
        problems = validate_dataset(dataset)
    except GGDataError as e:
        _fail(e)
    for p in problems:
        click.echo(p)
    if problems:
        click.echo(f"{dataset}: {len(problems)} problems", err=True)
        sys.exit(1)
    click.echo(f"{dataset}: valid")


@main.command("info")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def info_cmd(dataset, as_json):
    """Counts per category, shape class and split, grasps per object, failures, size on disk.

    \b
    Example:
      gg-data info smoke_ds
    """
    from goalgrasp_data.dataset.reader import dataset_info

    try:
        info = dataset_info(dataset)
    except GGDataError as e:
        _fail(e)
    if as_json:
        click.echo(json.dumps(info, indent=1))
        return
    s, g = info["scenes"], info["grasps"]
    click.echo(f"{info['dataset']}: pipeline {info['pipeline']}, schema {info['schema_version']}, "
               f"{info['generator']}")
    click.echo(f"scenes  {s['done']} of {s['planned']} built, {s['failed']} failed, {s['staged']} staged; "
               f"{info['shards']} shards, {info['size_mb']} MB")
    click.echo("splits  " + ", ".join(f"{k} {v}" for k, v in info["splits"].items()))
    click.echo("mix     " + ", ".join(f"{k} {v}" for k, v in info["mix"].items()))
    click.echo(f"objects {info['objects']} detected, per shape class: "
               + ", ".join(f"{k} {v}" for k, v in info["objects_per_shape_class"].items()))
    click.echo(f"{'category':<16}{'detected':>9}{'ground truth':>14}")
    cats = sorted(set(info["objects_per_category"]) | set(info["gt_objects_per_category"]))
    for c in cats:
        click.echo(f"{c:<16}{info['objects_per_category'].get(c, 0):>9}{info['gt_objects_per_category'].get(c, 0):>14}")
    line = (f"grasps  {g['candidates']} candidates, {g['accepted']} accepted; per object {g['per_object_mean']} "
            f"candidates, {g['accepted_per_object_mean']} accepted (median {g['accepted_per_object_median']}), "
            f"{g['objects_without_accepted']} objects without an accepted grasp")
    if "accepted_analytic_success" in g:
        line += f"; analytic success of accepted {g['accepted_analytic_success']:.3f}"
    click.echo(line)
    for reason, n in info["failure_reasons"].items():
        click.echo(f"failed  {n} x {reason}")
    if "note" in info:
        click.echo(f"note    {info['note']}")


@main.group("export")
def export_group():
    """Export a dataset to other formats."""


@export_group.command("graspnet")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Folder to write.")
@click.option("--camera", default="kinect", show_default=True, help="Camera folder name in the GraspNet layout.")
@click.option("--rejected", is_flag=True, help="Also export candidates a filter rejected.")
@click.option("--split", default=None, help="Only scenes of this split (train, val, test, novel).")
def export_graspnet_cmd(dataset, out, camera, rejected, split):
    """GraspNet-1Billion-style per-view grasps: OUT/<scene>/<camera>/0000.npy of (n, 17) rows
    [score, width, height, depth, R (9), t (3), object_id] in the camera frame (graspnetAPI
    GraspGroup().from_npy), plus rgb/depth PNGs and camK.npy.

    \b
    Example:
      gg-data export graspnet smoke_ds --out smoke_graspnet
    """
    from goalgrasp_data.dataset.export import export_graspnet

    try:
        n = export_graspnet(dataset, out, camera=camera, rejected=rejected, split=split)
    except GGDataError as e:
        _fail(e)
    click.echo(f"wrote {n['scenes']} scenes, {n['grasps']} grasps to {out}")


@main.command("review")
@click.argument("source", type=click.Path(exists=True))
@click.option("--scene", "scenes", multiple=True, help="Scene id to include (repeatable; default: all).")
@click.option("--grasps", "grasps_npz", type=click.Path(dir_okay=False, exists=True), default=None,
              help="With a single capture folder as SOURCE: the .npz of `gg-data grasps`.")
@click.option("--save", "save", type=click.Path(dir_okay=False), default=None, help="Write a .rrd file (headless).")
@click.option("--spawn", is_flag=True, help="Stream to a native rerun viewer started now.")
@click.option("--serve", is_flag=True, help="Serve to a web viewer on localhost.")
@click.option("--top-k", type=click.IntRange(min=0), default=5, show_default=True, help="Best accepted grasps drawn per object.")
@click.option("--all", "all_grasps", is_flag=True, help="Draw every accepted and rejected grasp.")
@click.option("--points-stride", type=click.IntRange(min=1), default=6, show_default=True,
              help="Every n-th depth pixel goes into the point cloud.")
@click.option("--xarm", "xarm_report", type=click.Path(dir_okay=False, exists=True), default=None,
              help="A check-xarm report of this dataset: draw its checked grasps, green = executable.")
def review_cmd(source, scenes, grasps_npz, save, spawn, serve, top_k, all_grasps, points_stride, xarm_report):
    """Look at a dataset (or one capture and its grasps) in rerun: RGB, depth, the point cloud,
    3D boxes (detected and ground truth), gripper wireframes coloured by score, rejected
    candidates coloured by filter, and a per-scene summary, on a timeline over scenes.

    \b
    Example:
      gg-data review smoke_ds --save smoke.rrd
      gg-data review smoke_ds --scene scene_000002 --all --spawn
      gg-data review scenes/scene_000003 --grasps grasps.npz --save one.rrd
      gg-data review smoke_ds --xarm xarm.json --save checked.rrd
    """
    from pathlib import Path

    from goalgrasp_data.review.recording import review_capture, review_dataset

    if sum([save is not None, spawn, serve]) != 1:
        _fail(GGDataError("give exactly one of --save FILE.rrd, --spawn or --serve"))
    try:
        if (Path(source) / "manifest.json").is_file():
            if grasps_npz:
                raise GGDataError("--grasps goes with a capture folder, not a dataset")
            n = review_dataset(source, list(scenes) or None, save, spawn, serve, top_k, all_grasps, points_stride,
                               xarm_report=xarm_report)
        else:
            if not grasps_npz:
                raise GGDataError(f"{source}: not a dataset (no manifest.json); for a capture folder give "
                                  "--grasps FILE.npz from `gg-data grasps`")
            n = review_capture(source, grasps_npz, save, spawn, serve, top_k, all_grasps, points_stride)
    except GGDataError as e:
        _fail(e)
    msg = f"{n['scenes']} scenes, {n['top']} top grasps, {n['rejected']} rejected candidates drawn"
    if save:
        kib = Path(save).stat().st_size / 1024
        msg += f"; {save}: {kib:.0f} KiB ({kib / max(n['scenes'], 1):.0f} KiB per scene)"
    click.echo(msg)
    if serve:
        click.echo("serving; press Ctrl-C to stop")
        import time

        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass


@main.command("check-xarm")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True))
@click.option("--sample", type=int, default=10, show_default=True, help="Scenes drawn from the dataset.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--extrinsic", type=click.Path(dir_okay=False, exists=True), default=None,
              help="JSON with base_from_cam (4x4, metres); default: the robot stands 0.45 m behind the table origin.")
@click.option("--sim", is_flag=True, help="Also replay each grasp in MuJoCo physics (synthetic scenes).")
@click.option("--per-object", type=click.IntRange(min=1), default=20, show_default=True,
              help="Best accepted grasps checked per object.")
@click.option("--device", default="xarm7", show_default=True, help="Robot and gripper model (xarm7: xArm7 + xArm Gripper).")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="Report JSON to write.")
def check_xarm_cmd(dataset, sample, seed, extrinsic, sim, per_object, device, out):
    """Will the dataset's grasps execute on an xArm7 with the xArm Gripper? Kinematic and
    collision checks per grasp (every failure recorded), optional physics replay, and a summary
    per reason, category and scene mix.

    \b
    Example:
      gg-data check-xarm smoke_ds --sample 6 --out xarm.json
      gg-data check-xarm tabletop-1000 --sample 50 --sim --out xarm_sim.json
    """
    from pathlib import Path

    from goalgrasp_data.dataset.store import atomic_write_bytes
    from goalgrasp_data.schemas import validate_json
    from goalgrasp_data.xarm.report import check_dataset

    try:
        rep = check_dataset(dataset, sample, seed, extrinsic, sim, per_object, device=device)
    except GGDataError as e:
        _fail(e)
    problems = validate_json(rep, "reports/xarm_check.v1")
    if problems:                                       # our own output: a bug, say so loudly
        _fail(GGDataError("report does not match its schema: " + "; ".join(problems[:3])))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(out), json.dumps(rep, indent=1).encode())
    s = rep["summary"]
    click.echo(f"{s['grasps']} grasps in {rep['sample']} scenes: {s['ok']} executable ({s['ok_rate']})")
    click.echo(f"{'failure':<28}{'grasps':>7}")
    for k, v in s["per_reason"].items():
        click.echo(f"{k:<28}{v:>7}")
    click.echo(f"{'category':<16}{'grasps':>7}{'ok rate':>9}")
    for k, v in s["per_category"].items():
        click.echo(f"{k:<16}{v['grasps']:>7}{v['ok_rate']:>9.3f}")
    for k, v in s["per_mix"].items():
        click.echo(f"mix {k:<12}{v['grasps']:>7}{v['ok_rate']:>9.3f}")
    if "sim" in s:
        click.echo(f"physics replay: {s['sim']['held']} of {s['sim']['grasps']} held ({s['sim']['success_rate']}); "
                   + ", ".join(f"{k} {v}" for k, v in s["sim"]["per_mix"].items()))
    click.echo(f"wrote {out}")


@main.command("replay-xarm")
@click.argument("report", type=click.Path(dir_okay=False, exists=True))
@click.option("--grasp", "grasp_id", required=True, help="Grasp id from the report (<scene_id>/<row>).")
@click.option("--robot", default=None, help="Controller IP address (needed with --move).")
@click.option("--move", is_flag=True, help="Really move the robot. Without it: a dry run that prints the commands.")
def replay_xarm_cmd(report, grasp_id, robot, move):
    """Execute one checked grasp on an xArm7 in joint space from our IK, at reduced speed.
    A dry run unless --move; before any motion the controller's FK is checked against ours.

    \b
    Example:
      gg-data replay-xarm xarm.json --grasp scene_000003/412
      gg-data replay-xarm xarm.json --grasp scene_000003/412 --robot 192.168.1.208 --move
    """
    from goalgrasp_data.xarm.replay import replay

    try:
        replay(report, grasp_id, robot, move, echo=click.echo)
    except GGDataError as e:
        _fail(e)


if __name__ == "__main__":
    main()


@main.command("label")
@click.argument("captures_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="RCV model folder for pre-labels (default: the shipped model). Loaded once, at start.")
@click.option("--port", type=click.IntRange(1, 65535), default=8765, show_default=True)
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
def label_cmd(captures_dir, model_dir, port, host, allow_hosts, keys_file, max_body_mb, max_objects, model_threads):
    """Label 2D boxes in the browser: RGB image, then the top and side projections of each box's
    frustum, level by level (the paper's Sec. IV). Writes CAPTURE/labels.json, which
    `gg-data rcv labels` turns into RCV training sets.

    \b
    Example:
      gg-data label captures/            # then open http://127.0.0.1:8765
      gg-data rcv labels captures/ --out labels && gg-data rcv train labels --out model
    """
    from goalgrasp_data.label.app import create_app, load_keys

    try:
        app = create_app(captures_dir, model_dir, load_keys(keys_file), host=host, allow_hosts=allow_hosts,
                         max_body_bytes=int(max_body_mb * 1e6), max_objects=max_objects, preload_model=True,
                         model_threads=model_threads)
    except GGDataError as e:
        _fail(e)
    import uvicorn

    shown = f"[{host}]" if ":" in host else ("127.0.0.1" if host in ("0.0.0.0", "::") else host)
    click.echo(f"labelling {captures_dir}: open http://{shown}:{port}  (Ctrl-C to stop; the model loads in the background)")
    uvicorn.run(app, host=host, port=port, log_level="warning")


@main.command("label-export")
@click.argument("captures_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--format", "fmt", type=click.Choice(["yolo", "coco"]), required=True)
@click.option("--out", "out", required=True, type=click.Path(), help="Folder (yolo) or .json file (coco) to write.")
@click.option("--val-fraction", type=click.FloatRange(0, 1), default=0.2, show_default=True,
              help="YOLO: share of images in val (by name hash).")
@click.option("--include", type=click.Choice(["done", "all"]), default="done", show_default=True,
              help="done: the images marked done (key r); all: also images with boxes that are not done yet.")
def label_export_cmd(captures_dir, fmt, out, val_fraction, include):
    """Export the RGB labels as a YOLO dataset (ultralytics data.yaml layout) or a COCO file.
    Both take the same images: those marked done, unless --include all. A capture that cannot be
    read is skipped with a warning; the others are exported.

    \b
    Example:
      gg-data label-export captures/ --format yolo --out rgb_yolo
      gg-data label-export captures/ --format coco --out rgb.json
    """
    from goalgrasp_data.label import interchange
    from goalgrasp_data.label.document import export_docs
    from goalgrasp_data.label.store import LabelStore
    from goalgrasp_data.synth.catalogue import load_catalogue

    try:
        store = LabelStore(captures_dir)
        docs, bad = store.read_all()
        classes = load_catalogue().names()
        docs = export_docs(docs, include)
        if fmt == "yolo":
            c = interchange.export_yolo(store, docs, classes, out, val_fraction)
            msg = f"wrote {out}: {c['train']} train / {c['val']} val images, {c['objects']} boxes"
        else:
            c = interchange.export_coco(store, docs, classes, out)
            msg = f"wrote {out}: {c['images']} images, {c['objects']} boxes"
        for cid, why in sorted({**bad, **c["skipped"]}.items()):
            click.echo(f"warning: skipped {cid}: {why}", err=True)
        click.echo(msg + ("" if include == "all" else " (images marked done; --include all for the rest)"))
    except GGDataError as e:
        _fail(e)


@main.command("label-import")
@click.argument("captures_dir", type=click.Path(file_okay=False, exists=True))
@click.argument("source", type=click.Path(exists=True))
@click.option("--format", "fmt", type=click.Choice(["yolo", "coco"]), required=True,
              help="yolo: a folder with data.yaml and labels/*.txt; coco: a .json file.")
def label_import_cmd(captures_dir, source, fmt):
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
        classes = load_catalogue().names()
        if fmt == "yolo":
            if not Path(source).is_dir():
                raise GGDataError(f"{source}: a YOLO import is a folder with data.yaml and labels/")
            boxes, unmatched = interchange.parse_yolo(interchange.read_yolo_folder(Path(source)), classes,
                                                      interchange.image_sizes(store))
        else:
            boxes, unmatched = interchange.parse_coco(Path(source).read_text(), classes, set(store.captures()), source)
        r = interchange.apply_import(store, boxes, unmatched)
    except GGDataError as e:
        _fail(e)
    click.echo(f"added {r['added']} boxes to {r['images']} images, skipped {r['skipped']} already there"
               + (f"; no capture for {len(r['unmatched'])} files: {', '.join(r['unmatched'][:5])}" if r["unmatched"] else ""))
