"""``gg-data import``: bring an RGB-D capture in from another tool's layout as a capture folder."""

from __future__ import annotations

import click

from goalgrasp_data.cli._common import Echo, fail, json_option, print_json
from goalgrasp_data.errors import GGDataError

#: a generic import whose median depth (mm assumed) is beyond this many metres is warned about:
#: likely 0.1 mm depth read as mm (0.65 m -> 6.5 m, still inside the refused-unit bounds)
FAR_MEDIAN_M = 3.0
#: the options each --from reads (the others are refused with it, so a typo is not ignored)
_KIND_OPTIONS = {"graspnet": {"camera", "view"}, "azure-kinect": {"frame"},
                 "generic": {"depth", "intrinsics", "depth_scale"}, "ours": set()}


@click.command("import")
@click.argument("src", type=click.Path(exists=True))
@click.option("--from", "kind", required=True, type=click.Choice(["ours", "graspnet", "azure-kinect", "generic"]),
              help="Layout of SRC: ours (a capture folder, checked and copied), graspnet (a GraspNet-1Billion "
                   "scene_XXXX folder, one view), azure-kinect (an Open3D Azure Kinect recorder folder, one frame), "
                   "generic (SRC is a colour image; give --depth and --intrinsics).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Capture folder to write (schemas/capture/README.md), outside SRC; an existing one is replaced "
                   "only if it is an unchanged import, or with --overwrite.")
@click.option("--overwrite", is_flag=True,
              help="Replace an existing --out (atomically; never one that is, holds or lies inside an input).")
@click.option("--camera", type=click.Choice(["kinect", "realsense"]), default=None,
              help="graspnet: which camera's view (default kinect).")
@click.option("--view", type=click.IntRange(min=0), default=None,
              help="graspnet: the view (ann_id, 0..255; default 0).")
@click.option("--frame", default=None,
              help="azure-kinect: the frame, a file stem (00012) or an index in sorted order (default 0, the first).")
@click.option("--depth", "depth", type=click.Path(dir_okay=False), default=None,
              help="generic: the depth file, registered to the colour image (same size, same pixel grid): "
                   "uint16 .png or integer .npy (units: --depth-scale, default mm), or float32 .npy / 32-bit "
                   ".tiff in metres (.exr only where the installed OpenCV reads it). NaN / inf / 0 = no reading.")
@click.option("--intrinsics", type=click.Path(dir_okay=False), default=None,
              help="generic: the colour camera's intrinsics, pixels: a JSON with K (3x3, row-major), Open3D's "
                   "intrinsic_matrix (9 numbers, column-major) or fx, fy, cx, cy (optional width, height checked "
                   "against the image, optional depth_scale; any other key is refused); a camK-style 3x3 .npy; or "
                   "a .txt of the 3x3 matrix (9 numbers, row by row).")
@click.option("--depth-scale", "depth_scale", type=float, default=None,
              help="generic: depth file units per metre (1000 = mm, 1 = metres, 10000 = 0.1 mm); default: the "
                   "intrinsics JSON's depth_scale, else 1000 for integer depth, 1 for float depth. graspnet and "
                   "azure-kinect read theirs from the files (factor_depth, config.json depth_scale).")
@click.option("--mask", "mask", type=click.Path(dir_okay=False), default=None,
              help="Any --from: an object mask over the colour image (same W x H): instance ids per pixel, 0 = "
                   "background, k = object k; a single-channel uint8/uint16 PNG or an integer .npy. Becomes "
                   "mask.png, in place of the source's own.")
@click.option("--workspace-mask", "workspace_mask", type=click.Path(dir_okay=False), default=None,
              help="Any --from: a workspace mask over the colour image (same W x H; nonzero = inside), e.g. "
                   "graspnet-baseline's workspace_mask.png. Becomes workspace_mask.png, in place of the source's "
                   "own (schemas/capture/README.md, Workspace).")
@json_option
def import_cmd(src, kind, out, overwrite, camera, view, frame, depth, intrinsics, depth_scale, mask, workspace_mask,
               as_json):
    """Import one RGB-D capture into our capture layout (schemas/capture/README.md).

    \b
    Depth: z-depth (along the optical axis, not ray length), registered to the colour image (the
    same W x H pixel grid: register it first, e.g. the Azure Kinect SDK's transformed depth or
    RealSense's align-to-colour). It is written as uint16 depth.png in 1/depth_scale m (the
    source's own scale, or mm for float depth) with camera.json; GraspNet's label image
    becomes mask.png when present (--mask gives one for any layout), graspnet-baseline's
    workspace_mask.png the capture's workspace_mask.png (--workspace-mask gives one for any
    layout); table_from_cam comes from GraspNet's poses, else null (estimated from the depth
    later). A median depth outside 0.05-15 m is refused as the wrong unit, with the
    --depth-scale that fits. An intrinsics JSON key this command does not read is refused by
    name. Every bad input exits 2 naming the file.

    \b
    Examples:
      gg-data import scenes/scene_0000 --from graspnet --camera realsense --view 12 --out caps/gn_0000_12
      gg-data import graspnet-baseline/doc/example_data --from graspnet --out caps/gn_example
      gg-data import recording/ --from azure-kinect --frame 00042 --out caps/desk
      gg-data import rgb.png --from generic --depth depth.npy --intrinsics camK.npy --out caps/mine
      gg-data import caps/desk --from ours --out backup/desk
    """
    from goalgrasp_data.scene.foreign_io import import_capture

    given = {k for k, v in (("camera", camera), ("view", view), ("frame", frame), ("depth", depth),
                            ("intrinsics", intrinsics), ("depth_scale", depth_scale)) if v is not None}
    wrong = given - _KIND_OPTIONS[kind]
    if wrong:
        fail(GGDataError(f"--{sorted(wrong)[0].replace('_', '-')} is not read with --from {kind}; "
                         f"--from {kind} takes {', '.join('--' + o.replace('_', '-') for o in sorted(_KIND_OPTIONS[kind])) or 'no other options'}"))
    if kind == "generic" and (depth is None or intrinsics is None):
        fail(GGDataError("--from generic needs --depth FILE and --intrinsics FILE beside the colour image SRC"))
    try:
        scene = import_capture(kind, src, out, overwrite=overwrite, camera=camera, ann_id=view, frame=frame,
                               depth=depth, intrinsics=intrinsics, depth_scale=depth_scale, mask=mask,
                               workspace_mask=workspace_mask)
    except (GGDataError, ValueError) as e:
        fail(e)
    except OSError as e:           # reading a source (a write's is an OutputError above)
        fail(GGDataError(f"{e.filename or src}: cannot be read: {e.strerror or e}"))
    import numpy as np

    cam, d, ws = scene.camera, scene.depth, scene.workspace
    valid = d > 0
    summary = {"out": str(out), "from": kind, "source": str(src), "width": cam.width, "height": cam.height,
               "K": cam.K.tolist(), "depth_scale": cam.depth_scale,
               "depth_valid_fraction": float(valid.mean()), "depth_median_m": float(np.median(d[valid])),
               "instance_mask": scene.instance_mask is not None, "table_from_cam": cam.table_from_cam is not None,
               "gt": scene.gt is not None,
               "workspace_mask": None if ws is None or ws.mask is None else ws.origin}
    echo = Echo(as_json)
    if summary["depth_median_m"] > FAR_MEDIAN_M and depth_scale is None and cam.depth_scale == 1000.0 \
            and kind == "generic":
        echo.err(f"warning: median depth {summary['depth_median_m']:.2f} m is far for a tabletop; if the depth file "
                 "is in 0.1 mm (RealSense SR300, PrimeSense/YCB-Video, arc-robot-vision), import again with "
                 "--depth-scale 10000")
    if as_json:
        print_json(summary)
        return
    echo(f"wrote {out}: {cam.width}x{cam.height}, fx {cam.K[0, 0]:.1f} fy {cam.K[1, 1]:.1f}, depth "
         f"{summary['depth_valid_fraction']:.0%} valid, median {summary['depth_median_m']:.3f} m, stored in "
         f"1/{cam.depth_scale:g} m; mask {'yes' if summary['instance_mask'] else 'no'}; workspace mask "
         f"{'from ' + summary['workspace_mask'] if summary['workspace_mask'] else 'no'}; table_from_cam "
         f"{'given' if summary['table_from_cam'] else 'none (estimated from the depth when needed)'}")
