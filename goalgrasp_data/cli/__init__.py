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


if __name__ == "__main__":
    main()
