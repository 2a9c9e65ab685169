"""``gg-data synth`` and ``gg-data info-scenes``: synthetic scenes."""

from __future__ import annotations

import click

from goalgrasp_data.cli._common import Echo, fail, json_option, print_json, quiet_option
from goalgrasp_data.errors import GGDataError

#: the camera poses of ``synth.compose.CAMERAS`` (spelt here so ``gg-data --help`` stays instant)
CAMERAS = ("stand", "down", "rolled", "steep", "any")


@click.command("synth")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Folder to write scene_NNNNNN/ capture folders into: new, empty, or one synth wrote (resumed).")
@click.option("--scenes", type=click.IntRange(min=0), required=True, help="Number of scenes (indices 0..N-1).")
@click.option("--seed", type=int, default=0, show_default=True, help="Dataset seed; scene i depends only on (seed, i).")
@click.option("--mix", default="single=0.3,multi=0.4,occluded=0.3", show_default=True,
              help="Scene types and weights: single (1 object), multi (2-8), occluded (a target about half hidden), "
                   "bin (1-8 objects in a tray with walls).")
@click.option("--catalogue", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Category catalogue YAML (default: pipelines/categories.yaml).")
@click.option("--camera", type=click.Choice(CAMERAS), default="stand", show_default=True,
              help="Camera pose: stand (45-75 deg above the horizon), down (straight down), rolled (a stand pose "
                   "rolled 180 deg), steep (75-89 deg), any (one of the four per scene).")
@click.option("--clutter", is_flag=True,
              help="Clutter outside a workspace: each scene's objects define a crop box (written as the capture's "
                   "workspace.json); a tall arm-like cylinder stands beyond its far side and one or two more "
                   "objects lie outside it.")
@click.option("--room", "room", default=None, metavar="KIND=WEIGHT,...",
              help="Scene kinds drawn per scene (docs/synth.md, Rooms): table, room (a finite table above a floor, "
                   "walls, furniture), tote (straight down), shelf (a bin seen horizontally), textured; e.g. "
                   "room=2,tote=1,shelf=1.")
@click.option("--depth-noise", "depth_noise", is_flag=True,
              help="Depth as real sensors give it: holes and flying pixels at edges, projector shadows, cropped "
                   "borders (with --room, or on table scenes).")
@quiet_option
def synth_cmd(out, scenes, seed, mix, catalogue, camera, clutter, room, depth_noise, quiet):
    """Render synthetic tabletop RGB-D scenes with ground truth.

    Each scene is a capture folder (rgb.png, depth.png in mm, camera.json, mask.png, gt.json,
    meshes/). Rerunning the same command resumes an interrupted run; on a complete folder it
    does nothing. Exit 3 when some scenes failed (listed on stderr).

    \b
    Example:
      gg-data synth --out scenes --scenes 100 --seed 7 --mix single=0.3,multi=0.4,occluded=0.3
      gg-data synth --out bins --scenes 20 --mix bin=1 --camera down
      gg-data synth --out cluttered --scenes 10 --mix multi=1 --clutter
      gg-data synth --out rooms --scenes 20 --room room=2,tote=1,shelf=1,textured=1 --depth-noise
    """
    from goalgrasp_data.cli._common import EXIT_PARTIAL
    from goalgrasp_data.synth.runner import check_synth_out, parse_kinds, parse_mix, run_synth

    echo = Echo()
    try:
        check_synth_out(out, catalogue)
        rooms = None
        if room or depth_noise:
            rooms = {"kinds": parse_kinds(room) if room else {"table": 1.0},
                     "depth_noise": bool(depth_noise)}
        rep = run_synth(out, scenes, seed, parse_mix(mix), catalogue, progress=not quiet, camera=camera,
                       clutter=clutter, room=rooms)
    except GGDataError as e:
        fail(e)
    if not rep.written and not rep.failed:
        echo(f"nothing to do: all {scenes} scenes are already in {out}")
    else:
        echo(f"wrote {len(rep.written)} scenes to {out} ({len(rep.skipped)} were already there)")
    for i, why in sorted(rep.failed.items()):
        echo.err(f"scene {i} failed: {why}")
    if rep.failed:
        raise SystemExit(EXIT_PARTIAL)


@click.command("info-scenes")
@click.argument("folder", type=click.Path(file_okay=False, exists=True))
@json_option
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
        fail(e)
    if as_json:
        print_json(s)
        return
    echo = Echo()
    echo(f"{s['scenes']} scenes, {s['objects']} objects in {s['folder']}")
    echo("scene types: " + ", ".join(f"{k} {v}" for k, v in sorted(s["per_mix"].items())))
    echo("categories:  " + ", ".join(f"{k} {v}" for k, v in s["per_category"].items()))
    mv = {k: (f"{v:.2f}" if v is not None else "-") for k, v in s["mean_visible_fraction"].items()}
    echo(f"mean visible fraction: single {mv['single']}, multi {mv['multi']}, occluded targets {mv['occluded_target']}")
    if s["failed"]:
        echo(f"failed scenes: {len(s['failed'])} (see synth.json)")
