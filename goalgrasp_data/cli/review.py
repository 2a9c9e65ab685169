"""``gg-data review``: rerun recordings of a dataset or of one capture and its grasps."""

from __future__ import annotations

import click

from goalgrasp_data.cli._common import (Echo, deprecated_option, fail, from_deprecated, given_paths, out_checked,
                                        overwrite_option, quiet_option, report_damaged)
from goalgrasp_data.errors import GGDataError


@click.command("review")
@click.argument("source", type=click.Path(exists=True))
@click.option("--scene", "scenes", multiple=True, help="Scene id to include (repeatable; default: all).")
@click.option("--grasps", "grasps_npz", type=click.Path(dir_okay=False, exists=True), default=None,
              help="With a single capture folder as SOURCE: the .npz of `gg-data grasps`.")
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Write a .rrd file (headless; written beside it and renamed into place when complete).")
@overwrite_option
@deprecated_option("--save", "--out", type=click.Path(dir_okay=False))
@click.option("--spawn", is_flag=True, help="Stream to a native rerun viewer started now.")
@click.option("--serve", is_flag=True, help="Serve to a web viewer on localhost.")
@click.option("--top-k", type=click.IntRange(min=0), default=5, show_default=True, help="Best accepted grasps drawn per object.")
@click.option("--all", "all_grasps", is_flag=True, help="Draw every accepted and rejected grasp.")
@click.option("--points-stride", type=click.IntRange(min=1), default=6, show_default=True,
              help="Every n-th depth pixel goes into the point cloud.")
@click.option("--xarm", "xarm_report", type=click.Path(dir_okay=False, exists=True), default=None,
              help="A check-xarm report of this dataset: draw its checked grasps, green = executable.")
@quiet_option
def review_cmd(source, scenes, grasps_npz, out, overwrite, spawn, serve, top_k, all_grasps, points_stride, xarm_report,
               quiet):
    """Look at a dataset (or one capture and its grasps) in rerun: RGB, depth, the point cloud,
    3D boxes (detected and ground truth), gripper wireframes coloured by score, rejected
    candidates coloured by filter, and a per-scene summary, on a timeline over scenes.

    \b
    Example:
      gg-data review smoke_ds --out smoke.rrd
      gg-data review smoke_ds --scene scene_000002 --all --spawn
      gg-data review scenes/scene_000003 --grasps grasps.npz --out one.rrd
      gg-data review smoke_ds --xarm xarm.json --out checked.rrd
    """
    from pathlib import Path

    from goalgrasp_data.review.recording import RecordingWriteError, review_capture, review_dataset

    out = from_deprecated("--out", out)
    if sum([out is not None, spawn, serve]) != 1:
        fail(GGDataError("give exactly one of --out FILE.rrd, --spawn or --serve"))
    out_checked(out, command="review", kind="file", overwrite=overwrite,
                inputs=[source, *given_paths(grasps_npz, xarm_report)])
    try:
        if (Path(source) / "manifest.json").is_file():
            if grasps_npz:
                raise GGDataError("--grasps goes with a capture folder, not a dataset")
            n = review_dataset(source, list(scenes) or None, out, spawn, serve, top_k, all_grasps, points_stride,
                               progress=not quiet, xarm_report=xarm_report, overwrite=overwrite)
        else:
            if not grasps_npz:
                raise GGDataError(f"{source}: not a dataset (no manifest.json); for a capture folder give "
                                  "--grasps FILE.npz from `gg-data grasps`")
            n = review_capture(source, grasps_npz, out, spawn, serve, top_k, all_grasps, points_stride,
                               overwrite=overwrite)
    except RecordingWriteError as e:                  # rerun's broken file sink can hang the exit: leave now
        import os
        import sys

        Echo.err(f"error: {e}")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(2)
    except GGDataError as e:
        fail(e)
    msg = f"{n['scenes']} scenes, {n['top']} top grasps, {n['rejected']} rejected candidates drawn"
    if out:
        kib = Path(out).stat().st_size / 1024
        msg += f"; {out}: {kib:.0f} KiB ({kib / max(n['scenes'], 1):.0f} KiB per scene)"
    echo = Echo()
    echo(msg)
    damaged = n.get("damaged", {})
    if damaged and serve:
        for sid, why in sorted(damaged.items()):
            Echo.err(f"damaged {sid}: {why}")
    if serve:
        echo("serving; press Ctrl-C to stop")
        import time

        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass
    report_damaged(damaged, "recording")
