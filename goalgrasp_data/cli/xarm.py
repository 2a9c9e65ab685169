"""``gg-data check-xarm`` and ``gg-data replay-xarm``: the grasps on an xArm7."""

from __future__ import annotations

import json

import click

from goalgrasp_data.cli._common import (Echo, deprecated_option, fail, from_deprecated, given_paths, json_option,
                                        out_checked, overwrite_option, print_json, quiet_option)
from goalgrasp_data.errors import GGDataError


@click.command("check-xarm")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True))
@click.option("--sample", type=click.IntRange(min=1), default=10, show_default=True, help="Scenes drawn from the dataset.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the scene sample.")
@click.option("--extrinsic", type=click.Path(dir_okay=False, exists=True), default=None,
              help="JSON with base_from_cam (4x4, metres); default: the robot stands 0.45 m behind the table origin.")
@click.option("--sim", is_flag=True, help="Also replay each grasp in MuJoCo physics (synthetic scenes).")
@click.option("--catalogue", type=click.Path(dir_okay=False, exists=True), default=None,
              help="With --sim: the catalogue file the dataset was built from (default pipelines/categories.yaml; "
                   "needed where its pipeline named its own: the replay regenerates the meshes from it, checked against the dataset's record).")
@click.option("--per-object", type=click.IntRange(min=1), default=20, show_default=True,
              help="Best accepted grasps checked per object.")
@click.option("--robot-model", "robot_model", default="xarm7", show_default=True,
              help="Robot and gripper model (xarm7: xArm7 + xArm Gripper).")
@deprecated_option("--device", "--robot-model")
@click.option("--min-conf", "min_conf", type=click.FloatRange(0, 1), default=None,
              help="Detections below this confidence are no targets unless named with --target "
                   "(default 0.1, measured: docs/xarm.md).")
@click.option("--target", "targets", multiple=True,
              help="Check this object as a target whatever its confidence: INDEX, SCENE_ID/INDEX or a category. "
                   "Repeatable.")
@click.option("--keepout", type=click.Path(dir_okay=False, exists=True), default=None,
              help='JSON of keep-out boxes, base frame, metres: {"boxes": [{"name": ..., "center": [x, y, z], '
                   '"size": [dx, dy, dz], "R": 3x3 (optional)}]}.')
@click.option("--stand", type=click.Choice(["pole", "none"]), default="pole", show_default=True,
              help="The camera's stand: a 40 mm column from the camera down to the table plane, or none.")
@click.option("--margins", type=click.Choice(["measured", "none"]), default="measured", show_default=True,
              help="Grow each box by its class's measured RCV uncertainty (xarm/box_margins.py), or not.")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="Report JSON to write.")
@overwrite_option
@json_option
@quiet_option
def check_xarm_cmd(dataset, sample, seed, extrinsic, sim, catalogue, per_object, robot_model, min_conf, targets,
                   keepout, stand, margins, out, overwrite, as_json, quiet):
    """Will the dataset's grasps execute on an xArm7 with the xArm Gripper? Kinematic and
    collision checks per grasp (every failure recorded), optional physics replay, and a summary
    per reason, category and scene mix. The collision world: the boxes grown by their measured
    uncertainty, the capture's observed points, the camera with its stand, and --keepout boxes;
    detections under --min-conf, or explained by a more confident one's box, are no targets.

    \b
    Example:
      gg-data check-xarm smoke_ds --sample 6 --out xarm.json
      gg-data check-xarm smoke_ds --keepout room.json --target scene_000003/2 --out xarm.json
      gg-data check-xarm tabletop-1000 --sample 50 --sim --out xarm_sim.json
    """
    from pathlib import Path

    from goalgrasp_data.dataset.store import atomic_write_bytes
    from goalgrasp_data.schemas import validate_json
    from goalgrasp_data.xarm.report import check_dataset

    from goalgrasp_data.xarm.world import DEFAULT_MIN_CONF, WorldConfig, read_keepout

    robot_model = from_deprecated("--robot-model", robot_model if robot_model != "xarm7" else None) or robot_model
    out_checked(out, command="check-xarm", kind="file", overwrite=overwrite,
                inputs=[dataset, *given_paths(extrinsic), *given_paths(keepout), *given_paths(catalogue)])
    try:
        world = WorldConfig(min_conf=DEFAULT_MIN_CONF if min_conf is None else min_conf, targets=tuple(targets),
                            keepout=read_keepout(keepout) if keepout else (), stand=stand, margins=margins)
        rep = check_dataset(dataset, sample, seed, extrinsic, sim, per_object, progress=not (quiet or as_json),
                            device=robot_model, world=world, catalogue=catalogue)
    except GGDataError as e:
        fail(e)
    problems = validate_json(rep, "reports/xarm_check.v1")
    if problems:                                       # our own output: a bug, say so loudly
        fail(GGDataError("report does not match its schema: " + "; ".join(problems[:3])))
    from goalgrasp_data.outputs import writing

    try:
        with writing(out):
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(Path(out), json.dumps(rep, indent=1).encode())
    except GGDataError as e:
        fail(e)
    s = rep["summary"]
    if as_json:
        print_json(s)
    echo = Echo(as_json)
    echo(f"{s['grasps']} grasps in {rep['sample']} scenes: {s['ok']} executable ({s['ok_rate']})")
    echo(f"{'failure':<28}{'grasps':>7}")
    for k, v in s["per_reason"].items():
        echo(f"{k:<28}{v:>7}")
    echo(f"{'category':<16}{'grasps':>7}{'ok rate':>9}")
    for k, v in s["per_category"].items():
        echo(f"{k:<16}{v['grasps']:>7}{v['ok_rate']:>9.3f}")
    for k, v in s["per_mix"].items():
        echo(f"mix {k:<12}{v['grasps']:>7}{v['ok_rate']:>9.3f}")
    if "sim" in s:
        sm = s["sim"]
        echo(f"physics replay, label view (top {per_object} per object): {sm['held']} of {sm['grasps']} held "
             f"({sm['success_rate']}); " + ", ".join(f"{k} {v}" for k, v in sm["per_mix"].items()))
        for k in ("visible", "occluded"):
            p = sm["paper_protocol"][k]
            echo(f"paper protocol, {k} targets (best executable grasp, one trial): {p['held']} of {p['tasks']} "
                 f"held ({p['success_rate']}; {p['attempted']} attempted)")
        c = sm["confusion"]
        echo(f"analytic success held {c['analytic_success']['held']} / dropped {c['analytic_success']['dropped']}"
             f", analytic failure held {c['analytic_failure']['held']} / dropped {c['analytic_failure']['dropped']}")
        echo("outcomes: " + ", ".join(f"{k} {v}" for k, v in sm["per_outcome"].items()))
    echo(f"wrote {out}")


@click.command("replay-xarm")
@click.argument("report", type=click.Path(dir_okay=False, exists=True))
@click.option("--grasp", "grasp_id", required=True, help="Grasp id from the report (<scene_id>/<row>).")
@click.option("--robot", default=None, help="Controller IP address (needed with --move).")
@click.option("--move", is_flag=True, help="Really move the robot. Without it: a dry run that prints the commands.")
@click.option("--dataset", type=click.Path(file_okay=False, exists=True), default=None,
              help="The dataset check-xarm read (default: the folder the report names); the checks are re-run on it.")
def replay_xarm_cmd(report, grasp_id, robot, move, dataset):
    """Execute one checked grasp on an xArm7 in joint space from our IK, at reduced speed.
    A dry run unless --move. With --move the arm must already stand at the ready pose (read from
    the controller, within 0.2 degrees per joint; jog it there first), and the controller's FK is
    checked against ours at every waypoint before any motion. Every joint move sent is one the
    checks covered: ready -> [via] -> pre-grasp, the approach waypoints, and back.
    Before anything is printed the report's digests are verified and the checks are re-run on
    the dataset: any difference from the report is refused. The plan it prints is the plan it sends.

    \b
    Example:
      gg-data replay-xarm xarm.json --grasp scene_000003/412
      gg-data replay-xarm xarm.json --grasp scene_000003/412 --robot 192.168.1.208 --move
    """
    from goalgrasp_data.xarm.replay import replay

    try:
        replay(report, grasp_id, robot, move, echo=click.echo, dataset=dataset)
    except GGDataError as e:
        fail(e)
