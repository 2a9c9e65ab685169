"""``gg-data grasps`` and ``gg-data eval-grasps``: dense heuristic grasps and their evaluation."""

from __future__ import annotations

import click

from goalgrasp_data.cli._common import (Echo, Stages, catalogue_option, deprecated_option, fail, from_deprecated, given_paths,
                                        json_or_out, json_or_out_option, out_checked, overwrite_option, print_json,
                                        profile_option, quiet_option, scene_dirs, write_json_atomic)
from goalgrasp_data.cli.plane import TABLE_FROM_CAM_HELP, workspace_option
from goalgrasp_data.errors import GGDataError

GRASP_CONFIG_HELP = "Grasp config YAML (gripper and grasp sections); default pipelines/grasp.yaml."


@click.command("grasps")
@click.argument("scene_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--boxes", default="rcv", show_default=True, metavar="rcv|gt|visible|visible-fit|labels|FILE.json",
              help="Box source: RCV (the shipped model unless --model), ground truth, the box around each "
                   "object's visible points (visible-fit: completed by RCV's geometry with the object's class, "
                   "no network), the capture's labels.json (its lifted 3D boxes), or a boxes file: "
                   "the boxes.json of `gg-data rcv detect` (box_cam, camera frame; or box_table with its "
                   "table_from_cam), fixed by hand if need be, or a labels.json. Detect once, generate often.")
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="RCV model folder for --boxes rcv and visible-fit (default: the shipped one).")
@click.option("--target", default=None, help="Mode 2: only this category (or object id); default all objects.")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="Output .npz file.")
@overwrite_option
@click.option("--seed", type=int, default=0, show_default=True, help="Sampling seed.")
@click.option("--grasp-config", "grasp_config", type=click.Path(dir_okay=False, exists=True), default=None,
              help=GRASP_CONFIG_HELP)
@click.option("--table-from-cam", "table_file", type=click.Path(dir_okay=False, exists=True), default=None,
              help=TABLE_FROM_CAM_HELP)
@workspace_option
@catalogue_option
@deprecated_option("--config", "--grasp-config", type=click.Path(dir_okay=False, exists=True))
@profile_option
def grasps_cmd(scene_dir, boxes, model_dir, target, out, overwrite, seed, grasp_config, table_file, workspace,
               catalogue_file, profile):
    """Dense heuristic grasps for the objects of one capture (paper Alg. 2).

    Writes an .npz with poses (N,4,4, camera frame: columns X approach, Y closing, Z; translation
    the grasp point), width, depth, score (M x confidence), stability (M), d1, d2, object_id,
    filter_bits (0 = passed Eq. 2-5) and kind, plus the per-object boxes. Prints a summary.

    \b
    Example:
      gg-data grasps scenes/scene_000003 --out grasps.npz
      gg-data grasps scenes/scene_000003 --boxes gt --target mug --out mug.npz
      gg-data rcv detect captures/desk --out boxes.json     # detect once, fix boxes.json by hand
      gg-data grasps captures/desk --boxes boxes.json --out grasps.npz
      gg-data grasps captures/desk --workspace bin_inside.json --out grasps.npz
      gg-data grasps captures/desk --boxes boxes.json --catalogue my_objects.yaml --out grasps.npz

    Each box's class names its catalogue entry (--catalogue), whose shape class picks the grasp
    generator and whose grasp parameters it takes.
    """
    stages = Stages(profile)
    with stages("imports of the command"):
        from goalgrasp_data.grasp.io import load_grasp_config, write_grasps_npz
        from goalgrasp_data.grasp.scene import scene_grasps
        from goalgrasp_data.grasp.sources import MODEL_SOURCES
        from goalgrasp_data.grasp.workspace import grasps_in_workspace, objects_in_workspace
        from goalgrasp_data.scene.workspace import resolve_workspace
        from goalgrasp_data.scene.capture_io import read_capture
        from goalgrasp_data.scene.plane_view import with_given_table
        from goalgrasp_data.synth.catalogue import load_catalogue

        from goalgrasp_data.outputs import writing

    grasp_config = from_deprecated("--grasp-config", grasp_config)
    out_checked(out, command="grasps", kind="file", overwrite=overwrite,
                inputs=[scene_dir, *given_paths(boxes, model_dir, grasp_config, table_file, workspace, catalogue_file)])
    echo = Echo()
    try:
        with stages("read the capture, configs, catalogue"):
            gripper, cfg = load_grasp_config(grasp_config)
            scene = with_given_table(read_capture(scene_dir), table_file)
            catalogue = load_catalogue(catalogue_file)
            source, boxes_file = _box_source(boxes, scene_dir)
            ws = resolve_workspace(scene, workspace)
        with stages("open the model"):
            model = _rcv_model(model_dir, catalogue) if source in MODEL_SOURCES else model_dir
            if profile and source in MODEL_SOURCES:
                for v in model.views:                    # the networks' sessions, timed apart
                    model._model(v)
        with stages(f"boxes ({source})"):
            objects, table_from_cam, skipped = objects_in_workspace(scene, ws, source, model, boxes_file,
                                                                    catalogue.names(), target=target)
        with stages("observed geometry"):
            from goalgrasp_data.grasp.observed import observation_from_scene

            obs = observation_from_scene(scene, table_from_cam) if cfg.observed_filters else None
        with stages("grasps (generate, filter, score)"):
            res = scene_grasps(objects, table_from_cam, catalogue, gripper, cfg, seed=seed, target=target,
                               observation=obs)
            res, n_out = grasps_in_workspace(res, ws, table_from_cam, scene.camera.K)
        with stages("write"), writing(out):
            write_grasps_npz(out, res, scene.camera, source, table_from_cam)
    except (GGDataError, ValueError) as e:
        fail(e)
    echo(f"{'id':>3} {'category':<15} {'candidates':>10} {'surviving':>9} {'best score':>10}")
    for j, o in enumerate(res.objects):
        g = res.of(j)
        ok = g.extra["filter_bits"] == 0
        best = f"{g.extra['score'][ok].max():.3f}" if ok.any() else "-"
        echo(f"{o.object_id:>3} {o.category:<15} {len(g):>10} {int(ok.sum()):>9} {best:>10}")
    for oid, why in sorted(skipped.items()):
        echo(f"{oid:>3} no {source} box: {why}")
    if ws is not None:
        echo(f"workspace {ws.to_record()['origin'] or '(given)'}: {n_out} grasps with their point outside it removed")
    if source in ("labels", "file"):
        echo(f"boxes from {boxes_file}")
    echo(f"wrote {len(res.grasps)} grasps ({int(res.survivors.sum())} surviving) to {out}")
    stages.report()


def _rcv_model(model_dir, catalogue):
    """The RCV model of ``model_dir`` (None: the shipped one) checked against ``catalogue``, whose
    size ranges it takes (``RCVModel.use_catalogue``)."""
    from goalgrasp_data.rcv.detect import RCVModel

    model = RCVModel(model_dir)
    model.use_catalogue(catalogue)
    return model


def _box_source(boxes: str, scene_dir) -> tuple[str, object]:
    """(source, boxes file or None) of ``--boxes``: a named source, ``labels`` (the capture's
    labels.json) or a file path."""
    from pathlib import Path

    from goalgrasp_data.grasp.sources import BOX_SOURCES

    if boxes in BOX_SOURCES:
        return boxes, None
    if boxes == "labels":
        return "labels", Path(scene_dir) / "labels.json"
    p = Path(boxes)
    if not p.is_file():
        raise GGDataError(f"--boxes {boxes}: not one of {', '.join(BOX_SOURCES)}, labels and not a file; give a "
                          "box source or the boxes.json of `gg-data rcv detect`")
    return "file", p


def _fmt(x):
    return f"{x:.3f}" if x is not None else "-"


@click.command("eval-grasps")
@click.argument("scenes_dir", type=click.Path(file_okay=False, exists=True))
@click.option("--boxes", type=click.Choice(["gt", "visible", "visible-fit", "rcv"]), default="gt", show_default=True,
              help="Box source for our grasps (rcv: the shipped model).")
@click.option("--grasps", "grasps_dir", type=click.Path(file_okay=False, exists=True), default=None,
              help="Score another detector instead: a folder of <scene_name>.npy (GraspNet 17-float rows) "
                   "or <scene_name>.npz (poses + widths), camera frame.")
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Write the results (summary and per-object records) as JSON here.")
@overwrite_option
@json_or_out_option
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Only the first N scenes.")
@click.option("--grasp-config", "grasp_config", type=click.Path(dir_okay=False, exists=True), default=None,
              help=GRASP_CONFIG_HELP)
@catalogue_option
@deprecated_option("--config", "--grasp-config", type=click.Path(dir_okay=False, exists=True))
@quiet_option
def eval_grasps_cmd(scenes_dir, boxes, grasps_dir, out, overwrite, json_arg, limit, grasp_config, catalogue_file,
                    quiet):
    """Score grasps on synthetic scenes with the paper's Table I protocol.

    Top-5 grasps per object, mean of M x beta, with beta the analytic success on the true meshes
    (collision-free, two-sided contact, force closure at mu = 0.4). Split single / multi /
    occluded; success shares per shape class and category. A scene whose grasps fail (our
    pipeline raises, or a --grasps file is missing or unreadable) counts 0 for all its objects.
    Exit 3 when some scenes could not be scored or their grasps failed (a missing --grasps file
    alone is listed, exit 0).

    \b
    Example:
      gg-data synth --out scenes --scenes 30 --seed 1
      gg-data eval-grasps scenes --boxes gt --out eval.json
    """
    from pathlib import Path

    from tqdm import tqdm

    from goalgrasp_data.cli._common import EXIT_PARTIAL
    from goalgrasp_data.grasp.evaluate import aggregate, evaluate_scene, records_to_json
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.grasp.sources import MODEL_SOURCES
    from goalgrasp_data.synth.catalogue import load_catalogue

    out, as_json = json_or_out(json_arg, out)
    grasp_config = from_deprecated("--grasp-config", grasp_config)
    out_checked(out, command="eval-grasps", kind="file", overwrite=overwrite,
                inputs=[scenes_dir, *given_paths(grasps_dir, grasp_config, catalogue_file)])
    dirs = scene_dirs(scenes_dir, limit)
    try:
        gripper, cfg = load_grasp_config(grasp_config)
        catalogue = load_catalogue(catalogue_file)
        model = _rcv_model(None, catalogue) if boxes in MODEL_SOURCES and not grasps_dir else None
    except GGDataError as e:
        fail(e)
    records, extras, failed = [], [], {}
    for d in tqdm(dirs, desc="eval", unit="scene", disable=quiet or as_json):
        ext = None
        if grasps_dir:
            cands = [Path(grasps_dir) / f"{d.name}{s}" for s in (".npy", ".npz")]
            ext = next((c for c in cands if c.is_file()), cands[0])
        try:
            r, e = evaluate_scene(d, catalogue, gripper, cfg, boxes, ext, model=model)
            records += r
            extras.append(e)
        except Exception as err:  # noqa: BLE001 - a scene whose ground truth cannot be read: the rest goes on
            failed[d.name] = str(err) if isinstance(err, (GGDataError, ValueError)) else f"{type(err).__name__}: {err}"
    summary = aggregate(records, extras)
    summary.update(scenes=len(dirs) - len(failed), failed=failed, boxes=boxes if not grasps_dir else "external")
    if out:
        write_json_atomic(out, {"summary": summary, "objects": records_to_json(records)})
    if as_json:
        print_json(summary)
    echo = Echo(as_json)
    echo(f"{'split':<18}{'objects':>8}{'top-5 M x beta':>16}{'top-5 success':>15}   paper")
    paper = summary["paper_table_1"]
    for k in ("overall", "single", "multi", "occluded", "occluded_targets", "graspable_objects"):
        v = summary[k]
        ref = paper.get("mean" if k == "overall" else k)
        echo(f"{k:<18}{v['objects']:>8}{_fmt(v['top5_m_beta']):>16}{_fmt(v['top5_success']):>15}   "
             f"{ref if ref is not None else ''}")
    echo("success share of surviving grasps per shape class: " + ", ".join(
        f"{k} {v['success_share']:.2f}" for k, v in summary["per_shape_class"].items()))
    for name, why in failed.items():
        Echo.err(f"{name} failed (ground truth unreadable, not scored): {why}")
    for name, why in summary["grasp_errors"].items():
        Echo.err(f"{name}: no grasps ({why}); its objects count 0")
    if summary["missing_grasp_files"]:
        Echo.err(f"{len(summary['missing_grasp_files'])} scenes have no grasp file in {grasps_dir} and count 0 "
                 f"for all their objects: {', '.join(summary['missing_grasp_files'])}")
    for name, off in summary["origin_offsets_m"].items():
        Echo.err(f"{name}: most grasps meet no object, but would {off * 100:.0f} cm further along the approach: "
                 "grasp origins must be the grasp point (GraspNet convention), not a hand-base or flange frame")
    if failed or summary["grasp_errors"]:
        raise SystemExit(EXIT_PARTIAL)

