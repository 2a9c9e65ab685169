"""``gg-data plane``: the table plane of a capture, shown and written."""

from __future__ import annotations

import click

from goalgrasp_data.cli._common import Echo, fail, json_option, print_json
from goalgrasp_data.errors import GGDataError

TABLE_FROM_CAM_HELP = ("JSON file with the table plane to use (a 4x4 table_from_cam list, or a camera.json "
                       "holding one); it wins over the capture's own and over any estimate.")

WORKSPACE_HELP = ("Workspace: a workspace.json (crop box in the table frame, metres, and/or a mask PNG) or a mask "
                  "PNG (nonzero = inside), or 'none'. Wins over the pipeline's and the capture's own "
                  "(workspace.json / workspace_mask.png); 'none' ignores them. Objects, boxes and grasps outside it "
                  "are left out; its outside still counts as an obstacle.")


def workspace_option(f):
    """``--workspace FILE|none`` (see ``WORKSPACE_HELP``)."""
    return click.option("--workspace", "workspace", default=None, metavar="FILE|none", callback=_check_workspace,
                        help=WORKSPACE_HELP)(f)


def _check_workspace(ctx, param, value):
    from pathlib import Path

    if value is None or value == "none" or Path(value).is_file():
        return value
    raise click.BadParameter(f"{value!r}: no such file; give a workspace.json, a mask PNG or 'none'")


def parse_crop(text: str | None):
    """``--crop XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX`` (camera frame, metres) as ``(lo, hi)`` or None."""
    if text is None:
        return None
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        fail(GGDataError(f"--crop {text!r}: give six numbers XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX (camera frame, metres)"))
    if len(v) != 6 or not all(lo < hi for lo, hi in zip(v[:3], v[3:], strict=True)):
        fail(GGDataError(f"--crop {text!r}: give six numbers XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX with each minimum "
                         "below its maximum (camera frame, metres)"))
    return v[:3], v[3:]


def parse_up(text: str | None):
    """``--up X,Y,Z`` (the up direction, against gravity, in the camera frame) as (3,) or None."""
    if text is None:
        return None
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(abs(x) < float("inf") for x in v) or not any(v):
        fail(GGDataError(f"--up {text!r}: give three numbers X,Y,Z, not all zero: the up direction (against "
                         "gravity) in the camera frame (x right, y down, z forward; a level camera has up 0,-1,0)"))
    return v


def refused(e, scene, pix, out) -> GGDataError:
    """A plane refusal (``PlaneRefused``) with the picture of its candidates written to ``out``
    and named in the message, or the message saying how to get one when there is no ``out``."""
    from goalgrasp_data.outputs import writing
    from goalgrasp_data.scene.plane_view import candidates_picture

    if out is None:
        return GGDataError(f"{e}; to see the candidates, rerun with --out PICTURE.png")
    with writing(out):
        candidates_picture(scene, e.candidates, pix, out, title="no clear table plane: the candidates")
    return GGDataError(f"{e}; the candidates are drawn in {out}")


@click.command("plane")
@click.argument("capture", type=click.Path(file_okay=False, exists=True))
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="PNG to write: the inliers over the colour image and the height map above the plane.")
@click.option("--write", "write", is_flag=True,
              help="Write the estimated table_from_cam into the capture's camera.json (atomically).")
@click.option("--overwrite", is_flag=True,
              help="Replace an existing --out picture (atomically; never one inside the capture's folder), and with "
                   "--write a table_from_cam the capture already has.")
@click.option("--crop", default=None, metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
              help="Workspace crop for the fit: only depth points inside this camera-frame box (metres) count.")
@click.option("--workspace", "workspace", default=None, metavar="FILE|none", callback=_check_workspace,
              help="Workspace for the fit (a workspace.json or mask PNG; default the capture's own): only depth "
                   "pixels inside its mask count. Its crop box is in the table frame, which is what is being "
                   "fitted, so it is not used here (use --crop).")
@click.option("--up", "up", default=None, metavar="X,Y,Z",
              help="The up direction (against gravity) in the camera frame, e.g. from an IMU: only planes within "
                   "15 deg of it are candidates. Default: the +z of the capture's base_from_cam, if it has one.")
@click.option("--pick", type=int, default=None, metavar="N",
              help="Take plane candidate N (as numbered in the picture of a refusal) whatever its score.")
@click.option("--seed", type=int, default=0, show_default=True, help="RANSAC seed.")
@json_option
def plane_cmd(capture, out, write, overwrite, crop, workspace, up, pick, seed, as_json):
    """Fit the table plane of a capture from its depth, show the fit, and optionally keep it.

    The table is the supporting plane among the large planes of the depth image: the camera is
    above it (the normal faces the camera centre, whatever the camera's roll), few points lie
    below it, the camera looks down onto it (or it is level with --up, or with the capture's
    base_from_cam), no table lies between it and the objects (a floor), and the objects touch
    it, clearly more than any other candidate. Where no candidate wins clearly the command
    refuses, draws the candidates into --out and names the flags that settle it (--pick, --up,
    --crop, --workspace). Prints the camera height, the plane's share of points and, when the
    capture has a table_from_cam, the angle between the two.
    A capture's own table_from_cam always wins where a command needs the plane: --write stores
    the fit there (refused over an existing one without --overwrite).

    \b
    Example:
      gg-data plane capture --out plane.png
      gg-data plane capture --write
    """
    import numpy as np

    from goalgrasp_data.geometry.plane import PlaneRefused, estimate_table_plane, points_in_crop, up_of_camera
    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.scene.plane_view import camera_height, plane_picture, write_table_into_capture
    from goalgrasp_data.scene.workspace import resolve_workspace

    from goalgrasp_data.cli._common import given_paths, out_checked
    from goalgrasp_data.outputs import writing

    box = parse_crop(crop)
    up_given = parse_up(up)
    out_checked(out, command="plane", kind="file", overwrite=overwrite, inputs=[capture, *given_paths(workspace)])
    try:
        scene = read_capture(capture)
        if write and scene.camera.table_from_cam is not None and not overwrite:
            raise GGDataError(f"{capture}/camera.json already holds a table_from_cam; pass --overwrite to "
                              "replace it with the fit")
        pts, pix = backproject(scene.depth, scene.camera.K, stride=2)
        ws = resolve_workspace(scene, workspace)
        if ws is not None and ws.mask is not None:           # the mask's pixels only
            keep = ws.mask[pix[:, 1], pix[:, 0]]
            pts, pix = pts[keep], pix[keep]
        up_used = up_given if up_given is not None else up_of_camera(scene.camera)
        T, best, cands = estimate_table_plane(pts, np.random.default_rng(seed), crop=box, up=up_used, pick=pick)
    except PlaneRefused as e:
        try:
            fail(refused(e, scene, pix, out))
        except GGDataError as e2:
            fail(e2)
    except GGDataError as e:
        fail(e)
    given = scene.camera.table_from_cam
    res = {"capture": str(capture), "table_from_cam": T.tolist(), "camera_height_m": camera_height(T),
           "inlier_fraction": float(best.inliers.sum() / max(points_in_crop(pts, box), 1)),
           "points": points_in_crop(pts, box),
           "up": None if up_used is None else [float(x) for x in up_used], "levelled": best.levelled,
           "optical_axis_onto_plane_deg": best.facing_deg, "planes_seen": len(cands),
           "angle_to_capture_table_deg": None if given is None else
           float(np.rad2deg(np.arccos(np.clip(T[2, :3] @ given[2, :3], -1.0, 1.0)))),
           "written": None, "picture": out,
           "workspace_mask": bool(ws is not None and ws.mask is not None)}
    try:
        if out:
            inl = np.zeros(scene.depth.shape, dtype=bool)
            p = pix[best.inliers]
            inl[p[:, 1], p[:, 0]] = True
            inl = np.maximum.reduce([np.roll(np.roll(inl, dy, 0), dx, 1) for dy in (0, 1) for dx in (0, 1)])
            with writing(out):
                plane_picture(scene, T, inl, out)
        if write:
            res["written"] = str(write_table_into_capture(capture, T))
    except GGDataError as e:
        fail(e)
    if as_json:
        print_json(res)
        return
    echo = Echo()
    echo(f"table plane of {capture}: camera {res['camera_height_m']:.3f} m above it, optical axis "
         f"{res['optical_axis_onto_plane_deg']:.1f} deg onto it, {100 * res['inlier_fraction']:.0f}% of "
         f"{res['points']} points on it ({res['planes_seen']} large planes seen)")
    if res["angle_to_capture_table_deg"] is not None:
        echo(f"the capture's own table_from_cam (which commands use) is {res['angle_to_capture_table_deg']:.2f} deg "
             "from this fit")
    if out:
        echo(f"wrote {out}")
    if write:
        echo(f"wrote table_from_cam into {res['written']}")
