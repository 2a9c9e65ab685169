"""``gg-data build-dataset``, ``validate``, ``info`` and ``export``: the HDF5 dataset."""

from __future__ import annotations

import click

from goalgrasp_data.cli._common import (EXIT_PARTIAL, Echo, catalogue_option, fail, given_paths, json_option,
                                        out_checked, overwrite_option, print_json, quiet_option, report_damaged)
from goalgrasp_data.cli.plane import workspace_option
from goalgrasp_data.errors import GGDataError


@click.command("build-dataset")
@click.option("--pipeline", "pipeline", required=True,
              help="Pipeline YAML (or a shipped name: smoke, tabletop-1000).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Dataset folder to write (or resume): new, empty or a dataset; never inside the pipeline's "
                   "captures folder.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes (local) or CPUs (ray).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: a process pool on this machine; ray: Ray tasks (pip install 'goalgrasp-data[ray]').")
@click.option("--ray-address", default=None, help="Connect to this Ray cluster instead of starting a local one.")
@click.option("--limit", type=click.IntRange(min=0), default=None, help="Build at most N missing scenes, then stop.")
@workspace_option
@catalogue_option
@quiet_option
def build_dataset_cmd(pipeline, out, workers, executor, ray_address, limit, workspace, catalogue_file, quiet):
    """Build the HDF5 dataset of a pipeline: scenes, 3D boxes and dense grasp labels.

    Rerunning the same command after an interruption (even kill -9) resumes and ends with
    the arrays an uninterrupted run writes; it also rebuilds a lost manifest from the shards and
    exactly the scenes of a damaged shard. One build per --out at a time (a lock). Scenes that
    fail are recorded and skipped; the command then exits with status 3 after building all the
    others and lists the failed scene ids (2: an error stopped the build).

    \b
    Example:
      gg-data build-dataset --pipeline smoke --out smoke_ds
      gg-data build-dataset --pipeline pipelines/tabletop-1000.yaml --out tabletop-1000 --workers 2
      gg-data build-dataset --pipeline mine.yaml --out mine_ds --workspace table_only.json
      gg-data build-dataset --pipeline my_captures.yaml --catalogue my_objects.yaml --out my_ds

    --catalogue wins over the pipeline's source.catalogue (which wins over the default); the
    dataset records the catalogue it was built with (root attribute catalogue).
    """
    from goalgrasp_data.dataset.pipeline import load_pipeline, with_catalogue, with_workspace
    from goalgrasp_data.dataset.runner import build_dataset

    try:
        p = load_pipeline(pipeline)
        if workspace is not None:                  # wins over the pipeline's workspace: key
            p = with_workspace(p, workspace)
        if catalogue_file is not None:
            p = with_catalogue(p, catalogue_file)
        _check_dataset_out(out, p, given_paths(pipeline, workspace, catalogue_file))
        rep = build_dataset(p, out, workers=workers, executor=executor, limit=limit, progress=not quiet,
                            ray_address=ray_address)
    except GGDataError as e:
        fail(e)
    echo = Echo()
    for note in rep.notes:
        Echo.err(f"note: {note}")
    echo(f"{out}: built {len(rep.built)} scenes, {len(rep.failed)} failed, {rep.already} already there, "
         f"of {rep.planned} ({rep.seconds:.1f} s)")
    if rep.rebuilt:
        echo(f"  rebuilt {len(rep.rebuilt)} damaged or lost scenes: {', '.join(sorted(rep.rebuilt))}")
    for sid, why in sorted(rep.failed.items()):
        echo(f"  failed {sid}: {why}")
    if rep.failed:
        Echo.err(f"{out}: {len(rep.failed)} scenes failed: {', '.join(sorted(rep.failed))}; fix them and rerun "
                 "to retry them")
        raise SystemExit(EXIT_PARTIAL)


def _is_dataset_folder(folder) -> bool:
    """A folder ``build-dataset`` writes into in place: it holds a manifest, shards, staged scenes
    or the build's lock (a build that has just started: the build then refuses naming its holder)."""
    from goalgrasp_data.dataset.store import LOCK, MANIFEST, SHARDS, STAGING

    return any((folder / n).exists() for n in (MANIFEST, SHARDS, STAGING, LOCK))


def _check_dataset_out(out, p, inputs) -> None:
    """``outputs.check_out`` for ``build-dataset``: ``out`` is new, empty or a dataset folder (resumed
    in place; nothing replaced), and is not, holds or lies in the pipeline's captures folder (a
    build inside it would take its own folder for a capture) or the files the pipeline names."""
    from goalgrasp_data.outputs import check_out

    caps = p.resolve(p.source["path"]) if p.source.get("kind") == "captures" else None
    named = [p.resolve(p.raw.get(k)) for k in ("model", "grasp_config")] + [p.resolve(p.source.get("catalogue"))]
    check_out(out, command="build-dataset", inputs=[*inputs, caps, *given_paths(*named)], walks=[caps],
              own=_is_dataset_folder)


@click.command("validate")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True))
@json_option
def validate_cmd(dataset, as_json):
    """Check a dataset: manifest and shards agree, every dataset has the layout's dtype and
    shape, rotations are orthonormal, widths within the stroke, CSR offsets consistent, no
    NaN, content hashes unchanged. Exit status 1 when a problem is found; 3 when what is built
    is valid but the dataset is not complete (no scene built, failed or unpacked scenes).

    \b
    Example:
      gg-data validate smoke_ds
      gg-data validate smoke_ds --json
    """
    from goalgrasp_data.dataset.reader import dataset_gaps, validate_dataset

    try:
        problems = validate_dataset(dataset)
        gaps = dataset_gaps(dataset)
    except GGDataError as e:
        fail(e)
    if as_json:
        print_json({"dataset": str(dataset), "valid": not problems and gaps is None, "problems": problems,
                    "incomplete": gaps})
    echo = Echo(as_json)
    for p in problems:
        echo(p)
    if problems:
        if not as_json:
            Echo.err(f"{dataset}: {len(problems)} problems")
        raise SystemExit(1)
    if gaps:
        if not as_json:
            Echo.err(gaps)
        raise SystemExit(EXIT_PARTIAL)
    echo(f"{dataset}: valid")


@click.command("info")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True))
@json_option
def info_cmd(dataset, as_json):
    """Counts per category, shape class and split, grasps per object, failures, size on disk.
    Failed scenes are listed by id, scenes that cannot be read with their shard; the exit status
    is then 3 (also when no scene is built or the build is unfinished).

    \b
    Example:
      gg-data info smoke_ds
    """
    from goalgrasp_data.dataset.reader import dataset_info

    try:
        info = dataset_info(dataset)
    except GGDataError as e:
        fail(e)
    if as_json:
        print_json(info)
        if info["unreadable"] or info["incomplete"]:
            raise SystemExit(EXIT_PARTIAL)
        return
    echo = Echo()
    s, g = info["scenes"], info["grasps"]
    echo(f"{info['dataset']}: pipeline {info['pipeline']}, schema {info['schema_version']}, {info['generator']}")
    echo(f"scenes  {s['done']} of {s['planned']} built, {s['failed']} failed, {s['staged']} staged; "
         f"{info['shards']} shards, {info['size_mb']} MB")
    echo("splits  " + ", ".join(f"{k} {v}" for k, v in info["splits"].items()))
    echo("mix     " + ", ".join(f"{k} {v}" for k, v in info["mix"].items()))
    echo(f"objects {info['objects']} detected, per shape class: "
         + ", ".join(f"{k} {v}" for k, v in info["objects_per_shape_class"].items()))
    cat = info.get("catalogue")
    if cat and "classes" in cat:
        echo(f"catalogue {len(cat['classes'])} classes, sha256 {str(cat['sha256'])[:12]}: " + ", ".join(cat["classes"]))
    echo(f"{'category':<16}{'detected':>9}{'ground truth':>14}")
    cats = sorted(set(info["objects_per_category"]) | set(info["gt_objects_per_category"]))
    for c in cats:
        echo(f"{c:<16}{info['objects_per_category'].get(c, 0):>9}{info['gt_objects_per_category'].get(c, 0):>14}")
    line = (f"grasps  {g['candidates']} candidates, {g['accepted']} accepted; per object {g['per_object_mean']} "
            f"candidates, {g['accepted_per_object_mean']} accepted (median {g['accepted_per_object_median']}), "
            f"{g['objects_without_accepted']} objects without an accepted grasp")
    if "accepted_analytic_success" in g:
        line += f"; analytic success of accepted {g['accepted_analytic_success']:.3f}"
    if "sim_replayed" in g:
        line += f"; physics replay (sim_verify) held {g['sim_held']:.3f} of {g['sim_replayed']} replayed"
    echo(line)
    for reason, n in info["failure_reasons"].items():
        echo(f"failed  {n} x {reason}")
    if info["failures"]:
        echo("failed scenes: " + ", ".join(info["failures"]))
    for sid, why in info["unreadable"].items():
        echo(f"unreadable {sid}: {why}")
    if "note" in info:
        echo(f"note    {info['note']}")
    if info["incomplete"]:
        Echo.err(info["incomplete"])
    if info["unreadable"] or info["incomplete"]:
        raise SystemExit(EXIT_PARTIAL)


@click.group("export")
def export_group():
    """Export a dataset to other formats."""


@export_group.command("graspnet")
@click.argument("dataset", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Folder to write: new, empty, or an unchanged export of this command (replaced whole).")
@click.option("--camera", default="kinect", show_default=True, help="Camera folder name in the GraspNet layout.")
@click.option("--rejected", is_flag=True, help="Also export candidates a filter rejected.")
@click.option("--split", default=None, help="Only scenes of this split (train, val, test, novel).")
@overwrite_option
@quiet_option
def export_graspnet_cmd(dataset, out, camera, rejected, split, overwrite, quiet):
    """GraspNet-1Billion-style per-view grasps: OUT/<scene>/<camera>/0000.npy of (n, 17) rows
    [score, width, height, depth, R (9), t (3), object_id] in the camera frame (graspnetAPI
    GraspGroup().from_npy), plus rgb/depth PNGs and camK.npy. Each scene is checked against
    its content hash first; damaged ones are skipped, listed, and the exit status is 3.

    \b
    Example:
      gg-data export graspnet smoke_ds --out smoke_graspnet
    """
    from goalgrasp_data.dataset.export import export_graspnet

    from goalgrasp_data.outputs import prepare_out

    out_checked(out, command="export graspnet", inputs=[dataset], overwrite=overwrite)
    try:
        with _writer_lock_of(out), \
                prepare_out(out, command="export graspnet", inputs=[dataset], overwrite=overwrite) as tmp:
            n = export_graspnet(dataset, tmp, camera=camera, rejected=rejected, split=split, progress=not quiet)
    except GGDataError as e:
        fail(e)
    Echo()(f"wrote {n['scenes']} scenes, {n['grasps']} grasps to {out}")
    report_damaged(n["damaged"], "export")


def _writer_lock_of(out):
    """A context that holds the writer's lock of ``out`` (``DATASET/.lock``, ``fcntl.flock``) when
    ``out`` holds a lock file, while an export replaces the folder: one that a build (or another
    export) is writing is refused, naming the holder, even with --overwrite. The lock file is only
    locked, never written (an unchanged export stays unchanged)."""
    import contextlib
    import fcntl
    import os
    import stat

    from goalgrasp_data.dataset.store import LOCK, DatasetError, _holder

    path = os.path.join(os.fspath(out), LOCK)
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):
            return contextlib.nullcontext()
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:                                   # no lock file: nobody writes the folder
        return contextlib.nullcontext()

    @contextlib.contextmanager
    def held():
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise DatasetError(f"--out {out}: is being written by {_holder(fd)}; one writer per dataset "
                                   "folder: wait for it to finish (or stop it), then rerun") from None
            yield
        finally:
            os.close(fd)

    return held()
