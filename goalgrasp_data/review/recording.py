"""``gg-data review``: rerun recordings of scenes, boxes and grasps (the I/O edge of review).

One recording, a ``scene`` timeline (one step per scene). Entities, all in the table frame
``world`` (z up, metres):

- ``world/camera`` the camera pose (``table_from_cam``); ``world/camera/image`` its pinhole
  with ``rgb`` (JPEG) beneath; ``world/camera/depth`` a half-resolution pinhole with the depth
  ``image`` (PNG, millimetres) beneath;
- ``world/points`` the back-projected depth (every ``points_stride``-th pixel), coloured;
- ``world/boxes/detected`` the scene's boxes (class, confidence); ``world/boxes/gt`` the ground
  truth where it exists;
- ``world/grasps/top`` the ``top_k`` best accepted grasps per object as gripper wireframes
  (real finger and palm geometry at the grasp's width and depth) coloured by score;
  ``world/grasps/all`` every accepted grasp when asked; ``world/grasps/rejected`` rejected
  candidates coloured (and labelled, via an annotation context) by the first filter that
  rejected them;
- ``world/xarm`` with a ``check-xarm`` report: the checked grasps as wireframes, green when
  executable, red when not (labelled with the reasons); the summary adds the counts;
- ``summary`` a per-scene markdown text.
A blueprint is sent so the viewer opens with the 3D view, the image and the summary.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError, GGDataError
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.outputs import OutputError
from goalgrasp_data.review.drawing import first_bit, gripper_wireframes, quaternions_xyzw, score_colours

APP_ID = "goalgrasp-data review"
FILTER_COLOURS = {1: (230, 25, 75), 2: (245, 130, 48), 4: (255, 225, 25), 8: (145, 30, 180),
                  16: (70, 240, 240), 32: (240, 50, 230), 64: (128, 0, 0), 128: (170, 255, 195)}


def blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="scene (table frame)", origin="world"),
            rrb.Vertical(rrb.Spatial2DView(name="camera", origin="world/camera/image"),
                         rrb.TextDocumentView(name="summary", origin="summary"), row_shares=[3, 2]),
            column_shares=[3, 2]),
        collapse_panels=True)


def _strips(W: np.ndarray) -> np.ndarray:
    return W.reshape(-1, 16, 3)


def _png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def summary_markdown(scene_id: str, attrs: dict, a: dict, categories: list[str], filter_names: dict) -> str:
    off = a["objects/grasp_offsets"]
    fb = a["grasps/filter_bits"]
    score = a["grasps/score"]
    lines = [f"# {scene_id}", "",
             f"split **{attrs.get('split', '-')}**, scene type **{attrs.get('mix') or '-'}**, "
             f"boxes from **{attrs.get('box_source', '-')}**", "",
             "| # | class | conf | candidates | accepted | best score |", "|---|---|---|---|---|---|"]
    for j, c in enumerate(a["objects/class_id"]):
        sl = slice(off[j], off[j + 1])
        acc = fb[sl] == 0
        best = f"{score[sl][acc].max():.3f}" if acc.any() else "-"
        lines.append(f"| {j} | {categories[c]} | {a['objects/confidence'][j]:.2f} | {off[j + 1] - off[j]} | "
                     f"{int(acc.sum())} | {best} |")
    rej = fb[fb != 0]
    if len(rej):
        lines += ["", "Rejected by (first failing filter): " + ", ".join(
            f"{filter_names.get(int(b), b)} {int((first_bit(rej) == b).sum())}" for b in sorted(set(first_bit(rej).tolist())))]
    if "grasps/quality/success" in a:
        q = a["grasps/quality/success"][fb == 0]
        if len(q):
            lines += ["", f"Analytic success of accepted grasps: {q.mean():.2f} ({int(q.sum())}/{len(q)})"]
    if "grasps/sim/outcome" in a:
        so = a["grasps/sim/outcome"]
        rep = so[so >= 0]
        if len(rep):
            lines += ["", f"Physics replay (sim_verify): {int((rep == 0).sum())} of {len(rep)} replayed grasps held"]
    if attrs.get("skipped_detections"):
        lines += ["", f"Detections without a box: {attrs['skipped_detections']}"]
    return "\n".join(lines)


def log_scene(rec, step: int, scene_id: str, attrs: dict, a: dict, gripper: GripperSpec, categories: list[str],
              filter_names: dict, top_k: int = 5, all_grasps: bool = False, rejected_k: int = 20,
              points_stride: int = 6, jpeg_quality: int = 80, xarm: list[dict] | None = None):
    """Log one scene (dataset layout arrays ``a``, ``schemas/dataset/hdf5.v1.json``) at ``step``."""
    import rerun as rr

    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.geometry.transforms import transform_points

    rec.set_time("scene", sequence=step)
    T = a["camera/table_from_cam"]
    K = a["camera/K"]
    W, H = (int(x) for x in a["camera/size"])
    rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
    rec.log("world/camera/image", rr.Pinhole(image_from_camera=K, resolution=[W, H],
                                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.15))
    if "rgb" in a:
        rec.log("world/camera/image/rgb", rr.Image(a["rgb"]).compress(jpeg_quality=jpeg_quality))
    if "depth" in a:
        # half resolution under its own pinhole (K scaled by 1/2): a quarter of the PNG bytes
        d2 = a["depth"][: H // 2 * 2, : W // 2 * 2].reshape(H // 2, 2, W // 2, 2)[:, 0, :, 0]
        K2 = K * np.array([[0.5], [0.5], [1.0]])
        K2[:2, 2] = (K[:2, 2] + 0.5) / 2 - 0.5
        mm = np.clip(np.round(d2 * 1000), 0, 65535).astype(np.uint16)
        rec.log("world/camera/depth", rr.Pinhole(image_from_camera=K2, resolution=[W // 2, H // 2],
                                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1))
        rec.log("world/camera/depth/image", rr.EncodedDepthImage(_png(mm), media_type="image/png", meter=1000.0))
        pts, pix = backproject(a["depth"], K, stride=points_stride)
        cols = a["rgb"][pix[:, 1], pix[:, 0]] if "rgb" in a and len(pts) else None
        rec.log("world/points", rr.Points3D(transform_points(T, pts).astype(np.float32), colors=cols, radii=0.0015))
    labels = [f"{categories[c]} {p:.2f}" for c, p in zip(a["objects/class_id"], a["objects/confidence"], strict=True)]
    k = len(labels)
    rec.log("world/boxes/detected", rr.Boxes3D(
        centers=a["objects/box_center"].reshape(k, 3), half_sizes=a["objects/box_size"].reshape(k, 3) / 2,
        quaternions=quaternions_xyzw(a["objects/box_R"]), labels=labels, colors=[(60, 180, 75)] * k,
        radii=0.002))
    if "gt_objects/box_center" in a:
        g = len(a["gt_objects/box_center"])
        rec.log("world/boxes/gt", rr.Boxes3D(
            centers=a["gt_objects/box_center"], half_sizes=a["gt_objects/box_size"] / 2,
            quaternions=quaternions_xyzw(a["gt_objects/box_R"]),
            labels=[f"gt {categories[c]}" for c in a["gt_objects/class_id"]], colors=[(200, 200, 200)] * g,
            radii=0.001))
    P = a["grasps/pose"].astype(np.float64)
    Pt = np.einsum("ij,njk->nik", T, P) if len(P) else P
    fb, score = a["grasps/filter_bits"], a["grasps/score"]
    off = a["objects/grasp_offsets"]
    top, rej = [], []
    for j in range(k):                                           # per object, not per grasp
        idx = np.arange(off[j], off[j + 1])
        acc, bad = idx[fb[idx] == 0], idx[fb[idx] != 0]
        top.append(acc[np.argsort(-score[acc], kind="stable")[:top_k]])
        rej.append(bad if all_grasps else bad[np.argsort(-score[bad], kind="stable")[:rejected_k]])
    top = np.concatenate(top).astype(int) if top else np.zeros(0, int)
    rej = np.concatenate(rej).astype(int) if rej else np.zeros(0, int)
    hi = float(score.max()) if len(score) else 1.0

    def strips(sel):
        return _strips(gripper_wireframes(Pt[sel], a["grasps/width"][sel], a["grasps/depth"][sel], gripper))

    rec.log("world/grasps/top", rr.LineStrips3D(strips(top), colors=np.repeat(score_colours(score[top], 0, hi), 4, 0),
                                                radii=0.0008))
    if all_grasps:
        acc = np.flatnonzero(fb == 0)
        rec.log("world/grasps/all", rr.LineStrips3D(strips(acc), colors=np.repeat(score_colours(score[acc], 0, hi), 4, 0),
                                                    radii=0.0005))
    rec.log("world/grasps/rejected", rr.LineStrips3D(strips(rej), class_ids=np.repeat(first_bit(fb[rej]), 4),
                                                     radii=0.0005))
    text = summary_markdown(scene_id, attrs, a, categories, filter_names)
    if xarm:
        sel = np.array([g["grasp"] for g in xarm], int)
        ok = np.array([g["ok"] for g in xarm], bool)
        cols = np.where(ok[:, None], np.array([[40, 200, 60]]), np.array([[220, 40, 40]])).astype(np.uint8)
        labels = ["ok" if g["ok"] else ", ".join(g["reasons"]) for g in xarm]
        rec.log("world/xarm", rr.LineStrips3D(strips(sel), colors=np.repeat(cols, 4, 0), radii=0.0008,
                                              labels=[x for x in labels for _ in range(4)], show_labels=False))
        sims = [g["sim"]["held"] for g in xarm if g.get("sim") and "skipped" not in g["sim"]]
        text += (f"\n\nxArm7 check: {int(ok.sum())} of {len(ok)} checked grasps executable"
                 + (f"; physics replay held {sum(sims)} of {len(sims)}" if sims else ""))
    elif xarm is not None:
        rec.log("world/xarm", rr.Clear(recursive=False))
    rec.log("summary", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))
    return {"top": len(top), "rejected": len(rej), "xarm": len(xarm or [])}


class RecordingWriteError(OutputError):
    """The ``.rrd`` could not be written whole (full disk, ...). rerun's broken file sink can then
    hang the interpreter's exit, so the CLI exits at once after the message (``os._exit``)."""


def _staged(save: str | Path | None, inputs, overwrite: bool):
    """The staging of the ``.rrd`` to write (``outputs.prepare_out``), or None when streaming: the
    recording is written beside ``save`` and renamed over it when complete (``_finish``), so a
    kill or a full disk leaves the previous recording whole."""
    if save is None:
        return None
    from goalgrasp_data.outputs import prepare_out

    return prepare_out(save, command="review", inputs=inputs, overwrite=overwrite, kind="file")


def _finish(rec, staged) -> None:
    """Flush ``rec``; with a staged file, close it and rename it into place. A recording that
    could not be written whole (rerun's file writer stops on a full disk) is an ``OutputError``
    and the staging is removed."""
    import os

    try:
        if staged is None:
            rec.flush()
        else:
            _flush_file(rec, staged.path)
            rec.disconnect()                             # closes the file sink: everything is on disk
    except RuntimeError as e:
        if staged is None:
            raise
        staged.discard()
        free = os.statvfs(staged.out.parent).f_bavail * os.statvfs(staged.out.parent).f_frsize
        raise RecordingWriteError(f"--out {staged.out}: the recording could not be written ({e}; {free} bytes "
                                  f"free there); nothing was replaced. Free some space or choose another folder") from None
    if staged is not None:
        staged.commit()


#: seconds a flush to the .rrd may go without the file growing before the write counts as failed
#: (rerun's file writer can stop on a full disk and leave an unbounded flush waiting for good)
FLUSH_STALL_S = 20.0


def _flush_file(rec, path: Path) -> None:
    """``rec.flush()`` into the file ``path``, waited on in steps of 2 s while the file grows; a
    ``RuntimeError`` once it has not grown for ``FLUSH_STALL_S`` seconds."""
    import os
    import time

    last, since = -1, time.monotonic()
    while True:
        try:
            rec.flush(timeout_sec=2.0)
            return
        except RuntimeError as e:
            if "timed out" not in str(e).lower():        # the writer failed (e.g. "File-writer thread shut down")
                raise
            try:
                size = os.stat(path).st_size
            except OSError:
                size = -1
            if size != last:
                last, since = size, time.monotonic()
            elif time.monotonic() - since > FLUSH_STALL_S:
                raise RuntimeError(f"{e}; the file stopped growing at {size} bytes") from None


def _recording(save: str | Path | None, spawn: bool, serve: bool):
    import rerun as rr

    rec = rr.RecordingStream(APP_ID)
    if save is not None:
        rec.save(str(save))
    elif spawn:
        rec.spawn()
    elif serve:
        url = rec.serve_grpc()
        rr.serve_web_viewer(connect_to=url)
    else:
        raise ConfigError("give one of --out FILE.rrd, --spawn or --serve")
    rec.send_blueprint(blueprint())
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def _static(rec, filter_names: dict):
    import rerun as rr

    infos = [rr.AnnotationInfo(id=b, label=filter_names.get(b, str(b)), color=FILTER_COLOURS.get(b, (128, 128, 128)))
             for b in sorted(filter_names)]
    rec.log("world/grasps/rejected", rr.AnnotationContext(infos), static=True)


def review_dataset(dataset: str | Path, scene_ids: list[str] | None = None, save: str | Path | None = None,
                   spawn: bool = False, serve: bool = False, top_k: int = 5, all_grasps: bool = False,
                   points_stride: int = 6, progress: bool = True, xarm_report: str | Path | None = None,
                   overwrite: bool = False) -> dict:
    """Write (or stream) a recording of a dataset's scenes (all, or ``scene_ids``), with the
    results of a ``check-xarm`` report where one is given. Scenes that fail their content hash
    or cannot be read are left out and listed in the returned ``damaged`` ({scene id: why}).
    ``save`` is replaced atomically (``outputs``: an existing file only with ``overwrite``)."""
    from tqdm import tqdm

    from goalgrasp_data.dataset.reader import DatasetReader

    r = DatasetReader(dataset)
    ids = list(scene_ids) if scene_ids else r.scene_ids
    unknown = [s for s in ids if s not in set(r.scene_ids)]
    if unknown:
        raise ConfigError(f"--scene {unknown[0]!r}: no such scene in {dataset}; it has {len(r.scene_ids)} "
                          f"scenes, e.g. {r.scene_ids[:3]}")
    ra = r.root_attrs
    gripper = GripperSpec.from_dict(json.loads(ra.get("gripper", "{}")), where=f"{dataset}: gripper")
    filter_names = {int(k): v for k, v in json.loads(ra.get("filter_bits", "{}")).items()}
    cats = r.categories()
    xarm = None
    if xarm_report is not None:
        from goalgrasp_data.config_io import REPORT_MAX_BYTES, load_json_file

        try:
            rep = load_json_file(xarm_report, limit=REPORT_MAX_BYTES)
        except ConfigError as e:
            raise ConfigError(f"cannot read the check-xarm report: {e}") from None
        if rep.get("dataset") != Path(dataset).name:
            raise ConfigError(f"{xarm_report}: the report is for dataset {rep.get('dataset')!r}, not "
                              f"{Path(dataset).name!r}")
        xarm = {s["scene_id"]: s["grasps"] for s in rep.get("scenes", [])}
    staged = _staged(save, [dataset, xarm_report], overwrite)
    try:
        rec = _recording(staged and staged.path, spawn, serve)
        _static(rec, filter_names)
        counts = {"scenes": 0, "top": 0, "rejected": 0, "xarm": 0}
        damaged: dict[str, str] = {}             # scenes that fail their hash or cannot be read: skipped
        for sid, attrs, a in tqdm(r.scenes(ids, problems=damaged), total=len(ids), desc="review", unit="scene",
                                  disable=not progress):
            c = log_scene(rec, int(attrs["index"]), sid, attrs, a, gripper, cats, filter_names, top_k, all_grasps,
                          points_stride=points_stride, xarm=None if xarm is None else xarm.get(sid, []))
            for k in counts:
                counts[k] += 1 if k == "scenes" else c[k]
        _finish(rec, staged)
    except BaseException:
        if staged is not None:
            staged.discard()
        raise
    r.close()
    counts["damaged"] = damaged
    return counts


def arrays_from_capture(capture: str | Path, grasps_npz: str | Path) -> tuple[dict, dict, list[str]]:
    """A capture folder plus the ``.npz`` of ``gg-data grasps`` as dataset-layout arrays (boxes
    moved from the camera to the table frame), its attrs and the category list."""
    from goalgrasp_data.geometry.box3d import Box3D
    from goalgrasp_data.scene.points import table_from_cam_of
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.synth.catalogue import load_catalogue

    scene = read_capture(capture)
    p = Path(grasps_npz)
    if not p.is_file():
        raise GGDataError(f"{p}: grasps file not found; make one with `gg-data grasps {capture} --out {p.name}`")
    from goalgrasp_data.safe_read import load_npz

    d = load_npz(p, what="grasps")                     # every member's header checked before allocating
    need = {"poses", "width", "depth", "score", "filter_bits", "object_offsets", "objects_category",
            "objects_confidence", "objects_box_center_cam", "objects_box_size", "objects_box_R_cam"}
    if need - set(d):
        raise GGDataError(f"{p}: not a `gg-data grasps` file (missing {sorted(need - set(d))})")
    # the boxes are in the camera frame; back to the table frame the grasps were made in (stored
    # since the grasps file holds table_from_cam; older files: the capture's own or estimated one)
    T = np.asarray(d["table_from_cam"], float) if "table_from_cam" in d else table_from_cam_of(scene)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise GGDataError(f"{p}: table_from_cam must be a finite 4x4 matrix, got shape {T.shape}")
    cats = load_catalogue().names()
    boxes = [Box3D(c, s, R).transformed(T) for c, s, R in
             zip(d["objects_box_center_cam"], d["objects_box_size"], d["objects_box_R_cam"], strict=True)]
    unknown = [c for c in d["objects_category"] if str(c) not in cats]
    if unknown:
        raise GGDataError(f"{p}: category {unknown[0]!r} is not in the catalogue")
    a = {"camera/K": scene.camera.K, "camera/size": np.array([scene.camera.width, scene.camera.height]),
         "camera/table_from_cam": T, "rgb": scene.rgb, "depth": scene.depth,
         "objects/class_id": np.array([cats.index(str(c)) for c in d["objects_category"]], int),
         "objects/confidence": d["objects_confidence"],
         "objects/box_center": np.array([b.center for b in boxes]).reshape(-1, 3),
         "objects/box_size": np.array([b.size for b in boxes]).reshape(-1, 3),
         "objects/box_R": np.array([b.R for b in boxes]).reshape(-1, 3, 3),
         "objects/grasp_offsets": d["object_offsets"], "grasps/pose": d["poses"], "grasps/width": d["width"],
         "grasps/depth": d["depth"], "grasps/score": d["score"], "grasps/filter_bits": d["filter_bits"]}
    if scene.gt is not None:
        a.update({"gt_objects/box_center": np.array([o.box_table.center for o in scene.gt.objects]),
                  "gt_objects/box_size": np.array([o.box_table.size for o in scene.gt.objects]),
                  "gt_objects/box_R": np.array([o.box_table.R for o in scene.gt.objects]),
                  "gt_objects/class_id": np.array([cats.index(o.category) for o in scene.gt.objects])})
    attrs = {"index": 0, "box_source": str(d["box_source"]) if "box_source" in d else "-",
             "mix": scene.gt.mix if scene.gt is not None else ""}
    return a, attrs, cats


def review_capture(capture: str | Path, grasps_npz: str | Path, save=None, spawn=False, serve=False,
                   top_k: int = 5, all_grasps: bool = False, points_stride: int = 6, overwrite: bool = False) -> dict:
    """A recording of one capture and its grasps ``.npz`` (before a dataset exists); ``save`` is
    replaced atomically (``outputs``: an existing file only with ``overwrite``)."""
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.grasp.scene import FILTER_NAMES

    a, attrs, cats = arrays_from_capture(capture, grasps_npz)
    gripper, _ = load_grasp_config()
    staged = _staged(save, [capture, grasps_npz], overwrite)
    try:
        rec = _recording(staged and staged.path, spawn, serve)
        _static(rec, FILTER_NAMES)
        c = log_scene(rec, 0, Path(capture).name, attrs, a, gripper, cats, FILTER_NAMES, top_k, all_grasps,
                      points_stride=points_stride)
        _finish(rec, staged)
    except BaseException:
        if staged is not None:
            staged.discard()
        raise
    return {"scenes": 1, **c}
