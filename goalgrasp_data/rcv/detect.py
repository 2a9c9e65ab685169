"""``gg-data rcv detect``: recursive cross-view inference with a trained model folder; this module
is the network stage, what follows it is ``rcv.passes``.

1. The front detector finds each object's class, confidence and amodal 2D box in the RGB image
   (its per-class boxes grouped into one per object, ``group_front``); the crop classifier, when
   the model has one, gives each box's class probabilities from a crop of the RGB image.
2. Each box's frustum points (table frame, table removed) are rendered into top and side views;
   the top detector gives the footprint and yaw (oriented box), the side detector the height;
   ``lift_box`` turns them into a yaw-only 3D box.
3. The next level keeps the points inside that box (grown by ``GROW_M``) and renders views
   centred on it; repeat until the box changes less than ``iou_stop`` or ``max_levels``.
All crops of a level go to the detectors in one batched call per view; duplicates
(``rcv.passes.duplicates``) stop between levels. The final box is corrected by its points
(``refine_with_points``) and its class voted (``rcv.passes.vote``).
4. A second lift (ours) of boxes around the above-table points that no lifted box holds
   (``point_proposals``: connected blobs of those pixels), for one level, with a confidence below
   the front detector's, so objects the front detector missed (thin, or mostly hidden) are found.
5. The passes (``rcv.passes``): mode 1 runs ``AFTER_NETWORK`` (duplicates, grounding, completion,
   the bar and round fits, unsized proposals, explained points, then the real-capture passes),
   mode 2 (``detect_target``) its three lists. ``without=(name, ...)`` leaves passes or network
   options out; the older flags (``refine``, ``use_size_prior``, ``proposals``, ``complete``,
   ``fit_round``) map onto it.
Outputs per object: Box3D in the table frame and in the camera frame,
class (the one with the most confidence summed over the front view, the crop classifier and every
level's top and side views, weighed by how the box's size fits each class), confidence
(the front detection's), the points inside the final box (the paper's ``obj_pcs``), levels run, and why it
stopped. Objects that cannot be lifted are reported with their reason, never silently dropped.
The passes' functions and constants are importable from here under their old names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.geometry.box3d import Box3D, box_iou_3d, points_in_boxes
from goalgrasp_data.geometry.transforms import invert_rigid
from goalgrasp_data.rcv.crossview import lift_box, lift_boxes
from goalgrasp_data.rcv.labels import TABLE_SNAP_M, frustum_points, level_views
from goalgrasp_data.rcv.passes import AFTER_NETWORK, AFTER_TARGET, TARGET_LIFTED, TARGET_PROPOSALS, Context, \
    check_without, keep_rule, run_passes
from goalgrasp_data.rcv.passes.duplicates import suppress_duplicates
from goalgrasp_data.rcv.passes.vote import (SIZE_ABS_M, SIZE_SHORT_FACTOR, SIZE_SIGMA, SIZE_WEIGHT,  # noqa: F401
                                            VOTE_FLOOR, class_mean_sorted, class_scores, size_log_likelihood,
                                            voted_class)
from goalgrasp_data.rcv.model import DEFAULT_MODEL, RCVModel, catalogue_difference  # noqa: F401

#: names the passes took with them, importable from here as before (``__getattr__``)
_MOVED = {"rcv.passes.complete": ("COMPLETE_SHORT", "COMPLETE_HIDDEN_SHARE", "COMPLETE_DEPTH_M", "COMPLETE_GAIN",
                                  "complete_hidden", "complete_to_class", "_hidden_share"),
          "rcv.passes.ground": ("GROUND_MIN_GAP_M", "GROUND_HIDDEN_SHARE"),
          "rcv.passes.bars": ("BAR_SIZE_STD", "BAR_WIDTH_NOISE_M", "MERGE_BAR_ANGLE_DEG", "MERGE_EXTENT_PCT",
                              "MERGE_GAP_SAMPLES_PER_CM", "_bar_limits", "_bar_axis", "bar_limits"),
          "rcv.passes.round": ("LYING_ELONGATED", "round_kind"),
          "rcv.passes.duplicates": ("NMS_IOU_3D", "NMS_POINT_SHARE", "NMS_POINT_MARGIN_M"),
          "rcv.passes.explained": ("suppress_explained",),
          "rcv.passes.unsized": ("PROPOSAL_MIN_SIZE_LL",),
          "rcv.passes.inplace": ("ground_hidden_bottoms", "drop_unsized_proposals", "fit_bars", "merge_split_bars",
                                 "fit_round_bodies")}


def __getattr__(name):
    import importlib

    for mod, names in _MOVED.items():
        if name in names:
            return getattr(importlib.import_module(f"goalgrasp_data.{mod}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

#: recursion levels. Measured on 16 held-out scenes (seed 999, shipped model): mean best IoU
#: 0.326 / 0.346 / 0.344 / 0.339 after 1 / 2 / 3 / 4 levels at 0.49 / 0.52 / 0.72 / 0.87 s per
#: scene, so levels past 2 cost time and buy nothing (docs/rcv.md)
MAX_LEVELS = 2


@dataclass
class Detection:
    """One RCV object. box_table : yaw-only Box3D, table frame, metres. category, confidence.
    points_table : (n, 3) the frustum points inside the box. front_box : [u0, v0, u1, v1] px.
    levels : recursion levels run. stop : "converged" | "max_levels" | a failure reason
    (then box_table is None). source : "front" (the front detector's box), "points" (a box
    around points no front detection explained, ``point_proposals``, lifted by the cross views)
    or "blob" (a box fitted to such points that no network box explains, class
    ``unknown:<shape_class>``, ``rcv.passes.unknown``). votes : (n_classes,) the class votes
    summed over the views (``class_scores``' input), or None. support : the share of what the
    camera sees through the box that is its object (``rcv.passes.trust``), or None."""

    category: str
    confidence: float
    front_box: np.ndarray
    box_table: Box3D | None = None
    points_table: np.ndarray | None = None
    levels: int = 0
    stop: str = ""
    view_conf: dict = field(default_factory=dict)
    source: str = "front"
    votes: np.ndarray | None = None
    support: float | None = None


#: class vote (measured on 60 held-out scenes, seed 998, objects >= 90 % visible, mean IoU /
#: AP@0.25; docs/rcv.md): the best class per view only 0.645 / 0.806; every class each view
#: offers for the object (``group_front``, ``view_votes``) 0.656 / 0.825; plus a floor so the size
#: prior can pick a class no view offered 0.660 / 0.837; plus the crop classifier at weight 1:
#: 0.664 / 0.842, 3: 0.667 / 0.851, 6: 0.663 / 0.844
CLS_WEIGHT = 3.0
#: front boxes overlapping a more confident one by more than this 2D IoU are the same object
#: (ultralytics' own NMS threshold); their classes join its vote
FRONT_GROUP_IOU = 0.7


def iou_xyxy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """2D IoU (n, m) of axis-aligned boxes ``a`` (n, 4) and ``b`` (m, 4), xyxy pixels."""
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None] - inter, 1e-12)


def group_front(pred, n_classes: int, iou_thr: float = FRONT_GROUP_IOU):
    """One front box per object from the detector's per-class boxes (class-agnostic NMS that
    keeps what it suppresses): ``(boxes (k, 4), cls (k,), conf (k,), votes (k, n_classes))``,
    where ``votes[i, c]`` is the best confidence any box of class c overlapping box i gave. A
    weak classifier returns one object once per class it hesitates between; those become votes.
    Pixels."""
    xy, cl, cf = pred
    order = np.argsort(-cf, kind="stable")
    xy, cl, cf = xy[order], cl[order], cf[order]
    iou = iou_xyxy(xy, xy)
    keep: list[int] = []
    owner = np.full(len(cf), -1)
    for i in range(len(cf)):                       # greedy NMS over the (few) front boxes
        over = [a for a, j in enumerate(keep) if iou[i, j] > iou_thr]
        if over:
            owner[i] = over[0]
        else:
            owner[i] = len(keep)
            keep.append(i)
    votes = np.zeros((len(keep), n_classes))
    np.maximum.at(votes, (owner, cl), cf)
    k = np.array(keep, int)
    return xy[k], cl[k], cf[k], votes


def view_votes(pred, best: np.ndarray | None, n_classes: int, obb: bool) -> np.ndarray:
    """Class votes (n_classes,) of one cross view: per class, the best confidence of the boxes
    on the same object as the view's best box ``best`` (side: 2D IoU >= 0.5; top, oriented
    boxes [cu, cv, w, h, angle]: centre within 0.3 of its shorter side). Pixels."""
    v = np.zeros(n_classes)
    if best is None:
        return v
    boxes, cls, conf = pred
    if obb:
        near = np.linalg.norm(boxes[:, :2] - best[:2], axis=1) <= 0.3 * min(best[2], best[3])
    else:
        near = iou_xyxy(boxes, best[None])[:, 0] >= 0.5
    np.maximum.at(v, cls[near], conf[near])
    return v


def _best(pred):
    """The most confident box of a view: ``(box, class, confidence)`` or ``(None, -1, 0)``."""
    boxes, cls, conf = pred
    if len(conf) == 0:
        return None, -1, 0.0
    i = int(np.argmax(conf))
    return boxes[i], int(cls[i]), float(conf[i])


#: cross-view detections (top, side) at least this confident are candidates
CROSS_CONF = 0.01
#: candidates per cross view tried in ``pick_pair`` (the most confident)
PAIR_TOPK = 5
#: exponent of the 2D IoU in ``pick_pair``'s score
PAIR_IOU_POWER = 6.0


def pick_pair(top_pred, side_pred, top_view, side_view, box2d: np.ndarray, camera,
              cam_from_table: np.ndarray) -> tuple[int, int]:
    """The (top, side) detection pair of one crop whose lifted 3D box agrees best with the
    front box ``box2d`` [u0, v0, u1, v1] pixels: each of the ``PAIR_TOPK`` most confident top
    boxes [cu, cv, w, h, angle] and side boxes [u0, v0, u1, v1] (view pixels) is lifted
    (``lift_boxes``, table frame, metres), projected into the camera image (``camera.K``,
    ``cam_from_table`` (4, 4), metres; ``rcv.labels.front_boxes``), and the pair with the largest
    ``conf_top * conf_side * IoU_2d ** PAIR_IOU_POWER`` wins. A frustum holds every object behind
    or in front of the target, and the most confident cross-view box is often one of those; the
    front box says which object the crop is about. Indices into the predictions, or (-1, -1)
    when a view has none. Vectorised over the pairs."""
    from goalgrasp_data.geometry.transforms import rot_z
    from goalgrasp_data.rcv.labels import front_boxes

    tb, _, tc = top_pred
    sb, _, sc = side_pred
    if len(tc) == 0 or len(sc) == 0:
        return -1, -1
    ti = np.argsort(-tc, kind="stable")[:PAIR_TOPK]
    si = np.argsort(-sc, kind="stable")[:PAIR_TOPK]
    a, b = np.repeat(ti, len(si)), np.tile(si, len(ti))
    c, sz, yaw = lift_boxes(tb[a], sb[b], top_view, side_view, table_snap_m=TABLE_SNAP_M)
    fb = front_boxes(c, np.maximum(sz, 1e-4), rot_z(yaw).reshape(-1, 3, 3), camera, cam_from_table)
    ok = np.isfinite(fb).all(1)
    iou = np.zeros(len(a))
    if ok.any():
        iou[ok] = iou_xyxy(fb[ok], np.asarray(box2d, float)[None])[:, 0]
    score = tc[a] * sc[b] * iou ** PAIR_IOU_POWER
    k = int(np.argmax(score)) if score.max() > 0 else 0      # no overlap at all: the most confident pair
    return int(a[k]), int(b[k])


#: refinement by the object's points (measured on 60 held-out scenes, seed 998: mean IoU of
#: objects >= 90 % visible 0.540 -> 0.556; on the 30 of docs/rcv.md 0.493 -> 0.516).
#: Footprints at least this elongated take the points' yaw
REFINE_ELONGATED = 1.4
#: points within this of the detected box are the object's
REFINE_MARGIN_M = 0.01
#: a face whose points reach within this of it is seen: it moves half-way to the points
REFINE_SEEN_M = 0.02


def refine_with_points(box: Box3D, points_table: np.ndarray) -> Box3D:
    """The lifted box corrected by the frustum points it holds (table frame, metres; docs/rcv.md).

    1. Yaw: an elongated footprint (ratio >= ``REFINE_ELONGATED``) turns to the principal axis of
       its points' footprint, taken as the symmetric direction nearest the detected yaw.
    2. Extents: along each box axis, a face whose points come within ``REFINE_SEEN_M`` of it
       (or pass it) is seen, and moves half-way to the points' extent (1st / 99th percentile). A
       face the points stop short of is hidden, and the detector's amodal extent stands. The
       bottom stays on the table when it was there.
    Fewer than 20 points leave the box as it is."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box

    P = np.asarray(points_table, dtype=np.float64).reshape(-1, 3)
    inside = points_in_boxes(P, [box.center], [box.size], [box.R], margin=REFINE_MARGIN_M)[:, 0]
    if inside.sum() < 20:
        return box
    yaw = box.yaw
    if box.size[0] >= REFINE_ELONGATED * box.size[1]:
        q = P[inside, :2] - P[inside, :2].mean(0)
        ax = np.linalg.eigh(q.T @ q)[1][:, -1]
        cand = np.arctan2(ax[1], ax[0]) + np.arange(4) * np.pi / 2
        d = (cand - yaw + np.pi) % (2 * np.pi) - np.pi
        box = canonical_yaw_box(box.center, box.size[:2], box.size[2], yaw + d[np.argmin(np.abs(d))])
        inside = points_in_boxes(P, [box.center], [box.size], [box.R], margin=REFINE_MARGIN_M)[:, 0]
        if inside.sum() < 20:
            return box
    loc = (P[inside] - box.center) @ box.R
    lo_p, hi_p = np.percentile(loc, 1, axis=0), np.percentile(loc, 99, axis=0)
    lo_d, hi_d = -0.5 * box.size, 0.5 * box.size
    lo = np.where(lo_p <= lo_d + REFINE_SEEN_M, 0.5 * (lo_p + lo_d), lo_d)
    hi = np.where(hi_p >= hi_d - REFINE_SEEN_M, 0.5 * (hi_p + hi_d), hi_d)
    on_table = box.center[2] - 0.5 * box.size[2] <= 1e-6
    center = box.center + box.R @ (0.5 * (lo + hi))
    size = hi - lo
    if on_table:
        top = center[2] + 0.5 * size[2]
        center[2], size[2] = 0.5 * top, top
    return canonical_yaw_box(center, size[:2], size[2], box.yaw)


def no_box_without_points(dets: list, step: str) -> list:
    """The rule between passes (``rcv.passes.keep_rule``, after ``step``): a new list."""
    return keep_rule(dets, step)


def kept_summary(dets: list[Detection]) -> str:
    """One line: how many detections kept a box, and why the others did not (their ``stop``
    reasons counted, each reason with its numbers written N and what it says in parentheses or
    after a colon left out, so "duplicate of detection 3 (...)" and "... of detection 7 (...)"
    count as one reason)."""
    import re
    from collections import Counter

    def reason(stop: str) -> str:
        r = re.split(r"\s*[(:]", stop or "no reason", maxsplit=1)[0]
        return re.sub(r"(?<![\w.])-?\d+(\.\d+)?\b", "N", r).strip()

    kept = sum(d.box_table is not None for d in dets)
    why = Counter(reason(d.stop) for d in dets if d.box_table is None)
    rest = "; ".join(f"{n} {r}" for r, n in why.most_common())
    return f"kept {kept} box{'es' if kept != 1 else ''} of {len(dets)} detections" + (f" (no box: {rest})" if rest else "")


def _without(without, refine=True, use_size_prior=True, proposals=True, complete=True, fit_round=True) -> tuple:
    """``without`` (``rcv.passes.check_without``) with the older flags mapped onto it: ``refine``
    False -> "refine", ``use_size_prior`` -> "size_prior", ``proposals`` -> "proposals",
    ``complete`` -> "ground" and "complete", ``fit_round`` -> "fit_bars", "merge_bars", "fit_round"."""
    off = [n for flag, names in ((refine, ("refine",)), (use_size_prior, ("size_prior",)), (proposals, ("proposals",)),
                                 (complete, ("ground", "complete")), (fit_round, ("fit_bars", "merge_bars", "fit_round")))
           if not flag for n in names]
    return tuple(dict.fromkeys(check_without(without) + tuple(off)))


def detect_scene(scene, model: RCVModel, table_from_cam: np.ndarray, conf: float | None = None,
                 max_levels: int = MAX_LEVELS, iou_stop: float = 0.95, timings: dict | None = None,
                 refine: bool = True, use_size_prior: bool = True, proposals: bool = True,
                 complete: bool = True, fit_round: bool = True, extent: bool = True,
                 without: tuple = ()) -> list[Detection]:
    """Run RCV on one capture (see the module docstring). ``table_from_cam`` (4, 4) metres.
    ``conf`` is the front-view threshold (default: the model's ``detect_conf``). Then the passes
    of ``rcv.passes.AFTER_NETWORK``, leaving out those named in ``without``, which also takes the
    network stage's options: "refine" (no ``refine_with_points`` of the final boxes), "size_prior"
    (the class vote without ``size_log_likelihood``), "proposals" (no second lift around the
    points no detection explained, ``point_proposals``, at confidence ``PROPOSAL_CONF``). The
    older flags are the same as names in ``without`` (``_without``). ``extent`` False: no box is
    dropped for lying beyond the table's visible extent (a workspace restricts the points
    instead)."""
    without = _without(without, refine, use_size_prior, proposals, complete, fit_round)
    dets = lift_scene(scene, model, table_from_cam, conf, max_levels, iou_stop, timings, without)
    return run_passes(dets, Context(scene, model, table_from_cam, extent=extent), AFTER_NETWORK, without)


def lift_scene(scene, model: RCVModel, table_from_cam: np.ndarray, conf: float | None = None,
               max_levels: int = MAX_LEVELS, iou_stop: float = 0.95, timings: dict | None = None,
               without: tuple = ()) -> list[Detection]:
    """Mode 1's network stage alone: every front box lifted, then the point proposals (unless
    ``without`` names "proposals"); what ``detect_scene`` hands to its passes."""
    front = model.predict("front", [scene.rgb], model.detect_conf if conf is None else conf, timings)[0]
    boxes, cls, confs, fvotes = group_front(front, len(model.classes))
    args = (max_levels, iou_stop, timings, "refine" not in without, "size_prior" not in without)
    dets = _lift_front_boxes(scene, model, table_from_cam, boxes, cls, confs, fvotes, *args)
    if "proposals" not in without:
        pb = point_proposals(scene, [d.box_table for d in dets if d.box_table is not None], table_from_cam)
        dets += _lift_proposals(scene, model, table_from_cam, pb, min(max_levels, PROPOSAL_LEVELS), *args[1:])
    return dets


def _lift_proposals(scene, model, table_from_cam, pb, levels, iou_stop, timings, refine, use_size_prior,
                    probs=False) -> list[Detection]:
    """The point proposals' front boxes ``pb`` (k, 4) pixels lifted (``source`` "points",
    confidence ``PROPOSAL_CONF``, no front votes)."""
    extra = _lift_front_boxes(scene, model, table_from_cam, pb, np.zeros(len(pb), int), np.full(len(pb), PROPOSAL_CONF),
                              np.zeros((len(pb), len(model.classes))), levels, iou_stop, timings, refine,
                              use_size_prior, probs)
    for d in extra:
        d.source = "points"
    return extra


#: mode 2: a front box whose class vote before lifting (front detector + crop classifier) ranks
#: the target's class among its best ``TARGET_TOPK`` gets the full recursion (see ``detect_target``)
TARGET_TOPK = 2


def target_front_indices(target, classes: list[str], fvotes: np.ndarray) -> np.ndarray:
    """Indices of the front boxes mode 2 lifts for ``target``: an integer object id picks box
    ``id - 1`` (ids are 1-based, in ``detect_scene``'s order); a class name picks the boxes whose
    vote ``fvotes`` (k, n_classes) ranks it among the best ``TARGET_TOPK``. Raises ``ConfigError``
    for a class the model does not know."""
    k = len(fvotes)
    if isinstance(target, (int, np.integer)) or (isinstance(target, str) and target.isdigit()):
        i = int(target) - 1
        return np.array([i] if 0 <= i < k else [], int)
    if target not in classes:
        raise ConfigError(f"target {target!r} is not one of the model's classes {classes}")
    if k == 0:
        return np.zeros(0, int)
    c = classes.index(target)
    rank = (fvotes > fvotes[:, c:c + 1]).sum(axis=1)          # classes voted above the target's
    return np.flatnonzero(rank < TARGET_TOPK)


def detect_target(scene, model: RCVModel, table_from_cam: np.ndarray, target, conf: float | None = None,
                  max_levels: int = MAX_LEVELS, iou_stop: float = 0.95, timings: dict | None = None,
                  refine: bool = True, use_size_prior: bool = True,
                  complete: bool = True, fit_round: bool = True, extent: bool = True,
                  without: tuple = ()) -> tuple[list[Detection], list[Box3D]]:
    """Mode 2 of RCV (one target): lift only what the target's grasps need. ``table_from_cam``
    (4, 4) metres; ``target`` a class name or a 1-based object id (as ``detect_scene`` numbers them).

    The front detector and the crop classifier run on the whole image as in ``detect_scene`` (the
    same calls, so the same outputs); the front boxes the target may be (``target_front_indices``)
    get the full recursion, refinement and completion; the other objects get only their points'
    extent (``neighbour_boxes``) for Eq. 5 and the gripper filters. Returns ``(detections,
    neighbours)``: one Detection per front box, in ``detect_scene``'s order (so ids agree), the
    boxes not lifted with ``stop`` "not lifted: mode 2 ...", and the neighbours' boxes (table
    frame). A class target also gets the blobs of points no lifted box holds that the crop
    classifier ranks as the target (``TARGET_TOPK``) lifted as point proposals (one level,
    appended after the front boxes); the other blobs stay neighbours. An id beyond the front
    boxes (a point proposal of mode 1) runs ``detect_scene`` in full, and so does a class target
    that none of these boxes turns out to be (mode 2 never finds less than mode 1; a scene
    without the target pays for both).

    Against ``detect_scene``: a lifted box equals mode 1's up to the cross-view detectors'
    float32 noise between batch sizes (~1e-5 px), except where mode 1 suppresses it as a
    duplicate of another object (the passes ``duplicates`` and ``explained``), and an object whose class
    reaches the target only at a later level is a neighbour here; a point proposal is lifted from its blob here, which mode 1 cuts
    by all the lifted boxes, so its box may differ (docs/rcv.md). The passes: ``TARGET_LIFTED`` on
    the target's lifted boxes, ``TARGET_PROPOSALS`` once blobs were lifted, ``AFTER_TARGET`` on all
    (``rcv.passes``; ``extent`` and ``without`` as in ``detect_scene``)."""
    without = _without(without, refine, use_size_prior, True, complete, fit_round)
    refine, use_size_prior = "refine" not in without, "size_prior" not in without
    front = model.predict("front", [scene.rgb], model.detect_conf if conf is None else conf, timings)[0]
    boxes, cls, confs, fvotes = group_front(front, len(model.classes))
    probs = model.classify(scene.rgb, boxes, timings)             # the same batch as mode 1's
    votes = fvotes + CLS_WEIGHT * probs if probs is not None else fvotes
    idx = target_front_indices(target, model.classes, votes)
    is_id = not (isinstance(target, str) and not target.isdigit())
    if is_id and len(idx) == 0 and int(target) > len(boxes):     # a point proposal: only mode 1 knows it
        return detect_scene(scene, model, table_from_cam, conf, max_levels, iou_stop, timings, extent=extent,
                            without=without), []
    dets = [Detection(model.classes[int(c)], float(s), b, stop="not lifted: mode 2 lifts only the target's boxes")
            for b, c, s in zip(boxes, cls, confs, strict=True)]
    ctx = Context(scene, model, table_from_cam, extent=extent)
    lifted = _lift_front_boxes(scene, model, table_from_cam, boxes[idx], cls[idx], confs[idx], fvotes[idx],
                               max_levels, iou_stop, timings, refine, use_size_prior,
                               None if probs is None else probs[idx])
    lifted = run_passes(lifted, ctx, TARGET_LIFTED, without)
    held = [d.box_table for d in lifted if d.box_table is not None]
    nb, pb = _neighbour_blobs(scene, held, table_from_cam)
    extra = []
    if not is_id and len(pb) and "proposals" not in without:
        # blobs the crop classifier may call the target are lifted as mode 1 lifts point proposals
        pprobs = model.classify(scene.rgb, pb, timings)
        pv = CLS_WEIGHT * pprobs if pprobs is not None else np.zeros((len(pb), len(model.classes)))
        pick = target_front_indices(target, model.classes, pv)
        extra = _lift_proposals(scene, model, table_from_cam, pb[pick], min(max_levels, PROPOSAL_LEVELS), iou_stop,
                                timings, refine, use_size_prior, None if pprobs is None else pprobs[pick])
        both = run_passes(lifted + extra, ctx, TARGET_PROPOSALS, without)
        lifted, extra = both[:len(lifted)], both[len(lifted):]
        for j, d in zip(pick, extra, strict=True):
            if d.box_table is not None:
                nb[int(j)] = None                       # lifted: its own box stands for the blob
    for i, d in zip(idx, lifted, strict=True):
        dets[int(i)] = d
    dets += extra
    if not is_id and not any(d.category == target and d.box_table is not None for d in dets):
        # none of the cheap path's boxes is the target: what mode 1 finds only with every object
        # lifted (a blob that is the target once its neighbours' boxes cut it out) it finds here too
        return detect_scene(scene, model, table_from_cam, conf, max_levels, iou_stop, timings, extent=extent,
                            without=without), []
    return run_passes(dets, ctx, AFTER_TARGET, without), [b for b in nb if b is not None]


#: second pass (measured on three held-out sets, shipped model; docs/decisions.md): half-hidden
#: objects found 66 % -> 79 % (seed 997), mean IoU 0.421 -> 0.504; objects >= 90 % visible
#: unchanged or better. Below the front detector's own confidences, so a proposal never
#: outranks a detection in 3D suppression or in AP
PROPOSAL_CONF = 0.02
#: recursion levels for proposals (two bought nothing on seed 997: 0.505 / 0.695 against 0.512 / 0.696)
PROPOSAL_LEVELS = 1
#: pixels whose points (table frame) are higher than this may seed a proposal (the table's fringe is not)
PROPOSAL_MIN_Z_M = 0.008
#: points within this of a detected box are explained by it
PROPOSAL_MARGIN_M = 0.01
#: the smallest blob of such pixels (full-resolution count, after a 3 x 3 opening) that becomes a
#: proposal: 80 finds half-hidden lying screws (88-140 pixels after the opening; seed 303's two
#: occluded targets), with ``PROPOSAL_MIN_SIZE_LL`` refusing what it adds that no class fits
PROPOSAL_MIN_PIXELS = 80
#: the mask is built on every PROPOSAL_STRIDE-th row and column (a proposal only needs a blob's extent)
PROPOSAL_STRIDE = 2


def _free_blobs(scene, boxes_table: list[Box3D], table_from_cam: np.ndarray):
    """The blobs of pixels whose points (table frame, metres) are above the table and in none of
    ``boxes_table`` (grown by ``PROPOSAL_MARGIN_M``), on every ``PROPOSAL_STRIDE``-th pixel: a
    3 x 3 opening of that mask and its 8-connected components (OpenCV) of at least
    ``PROPOSAL_MIN_PIXELS`` (full-resolution count). Returns ``(pts (n, 3), label (n,), stats
    (k, 5), ids (k,))``: the free points, each one's component label in the opened mask (0: none),
    and the OpenCV stats and labels of the components kept."""
    import cv2

    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.geometry.transforms import transform_points

    H, W = scene.depth.shape[:2]
    S = PROPOSAL_STRIDE
    pts, px = backproject(scene.depth, scene.camera.K, stride=S)
    px = px // S
    pts = transform_points(table_from_cam, pts)
    free = pts[:, 2] > PROPOSAL_MIN_Z_M
    if boxes_table and free.any():
        held = points_in_boxes(pts[free], [b.center for b in boxes_table], [b.size for b in boxes_table],
                               [b.R for b in boxes_table], margin=PROPOSAL_MARGIN_M).any(axis=1)
        free[np.flatnonzero(free)[held]] = False
    mask = np.zeros(((H + S - 1) // S, (W + S - 1) // S), np.uint8)
    mask[px[free, 1], px[free, 0]] = 1
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    _, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] * S * S >= PROPOSAL_MIN_PIXELS)
    big = big[big > 0]
    return pts[free], lab[px[free, 1], px[free, 0]], stats[big], big


def point_proposals(scene, boxes_table: list[Box3D], table_from_cam: np.ndarray) -> np.ndarray:
    """Front boxes (k, 4) xyxy pixels around the blobs of pixels whose points (table frame,
    metres) are above the table and in none of ``boxes_table`` (grown by ``PROPOSAL_MARGIN_M``):
    a 3 x 3 opening of that pixel mask (on every ``PROPOSAL_STRIDE``-th pixel), its 8-connected
    components (OpenCV) of at least
    ``PROPOSAL_MIN_PIXELS``, each bounding box grown by 15 % and 3 px (``_free_blobs``). The cross
    views then lift them like front boxes, and the crop classifier and the cross views give their class."""
    _, _, st, _ = _free_blobs(scene, boxes_table, table_from_cam)
    return _blob_front_boxes(st, scene.depth.shape[:2])


def _blob_front_boxes(stats: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Front boxes (k, 4) xyxy pixels of ``_free_blobs``' component stats (grown by 15 % and 3 px)."""
    import cv2

    H, W = hw
    S = PROPOSAL_STRIDE
    st = np.asarray(stats, np.float64)
    if len(st) == 0:
        return np.zeros((0, 4))
    lo = S * st[:, [cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP]]
    hi = lo + S * st[:, [cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT]] - 1
    pad = 0.15 * (hi - lo) + 3
    return np.concatenate([np.maximum(lo - pad, 0), np.minimum(hi + pad, [W - 1, H - 1])], 1)


def neighbour_boxes(scene, boxes_table: list[Box3D], table_from_cam: np.ndarray) -> list[Box3D]:
    """Mode 2's other objects, from their points' extent alone (no cross-view detection): one
    yaw box (table frame, metres; ``yaw_box_from_points``, down to the table) around each blob of
    above-table points that none of ``boxes_table`` holds (``_free_blobs``, the blobs
    ``point_proposals`` would lift). Objects that touch merge into one box. Enough for the
    target's Eq. 5 clearance and gripper filters; a box covers what the camera saw of its
    objects, not what hides behind them. Vectorised over points; one box per blob."""
    boxes, _ = _neighbour_blobs(scene, boxes_table, table_from_cam)
    return [b for b in boxes if b is not None]


def _neighbour_blobs(scene, boxes_table, table_from_cam):
    """``neighbour_boxes`` per blob (None for a blob of fewer than 3 points) and the blobs' front
    boxes (k, 4) pixels (``_blob_front_boxes``)."""
    from goalgrasp_data.geometry.box3d import yaw_box_from_points

    pts, lab, st, ids = _free_blobs(scene, boxes_table, table_from_cam)
    fb = _blob_front_boxes(st, scene.depth.shape[:2])
    if len(ids) == 0:
        return [], fb
    keep = np.isin(lab, ids)
    pts, lab = pts[keep], lab[keep]
    order = np.argsort(lab, kind="stable")
    pts, lab = pts[order], lab[order]
    starts = np.searchsorted(lab, ids, side="left")
    ends = np.searchsorted(lab, ids, side="right")
    return [yaw_box_from_points(pts[a:b], z_min=0.0) if b - a >= 3 else None
            for a, b in zip(starts, ends, strict=True)], fb


def _lift_front_boxes(scene, model, table_from_cam, boxes, cls, confs, fvotes, max_levels, iou_stop, timings,
                      refine, use_size_prior, probs=False) -> list[Detection]:
    """The recursion of ``detect_scene`` for a set of front boxes (k, 4) pixels with their
    classes, confidences and class votes (k, n_classes): one Detection per box, duplicates
    among them stopped between levels (not yet against other sets). ``probs``: the crop
    classifier's probabilities of these boxes when the caller has them (``detect_target``), else
    they are computed here."""
    if probs is False:
        probs = model.classify(scene.rgb, boxes, timings)
    if probs is not None:
        fvotes = fvotes + CLS_WEIGHT * probs
    cam_from_table = invert_rigid(table_from_cam)
    dets, state = [], []
    for b, c, s, fv in zip(boxes, cls, confs, fvotes, strict=True):
        d = Detection(model.classes[int(c)], float(s), b)
        pts, cols = frustum_points(scene, b, table_from_cam)
        if len(pts) < 10:
            d.stop = f"its 2D box holds {len(pts)} valid depth points above the table (need 10)"
        else:
            state.append([d, pts, cols, None, fv.copy()])
        dets.append(d)
    for level in range(1, max_levels + 1):
        active = [st for st in state if not st[0].stop]
        if not active:
            break
        views = []
        for st in active:
            _, _, v = level_views(st[1], st[2], table_from_cam, st[3])
            views.append(v)
        ok = [v is not None for v in views]
        tops = model.predict("top", [v["top"].image for v, k in zip(views, ok, strict=True) if k], CROSS_CONF, timings)
        sides = model.predict("side", [v["side"].image for v, k in zip(views, ok, strict=True) if k], CROSS_CONF, timings)
        j = 0
        for st, v, k in zip(active, views, ok, strict=True):
            d = st[0]
            d.levels = level
            if not k:
                d.stop = "no points left inside the previous level's box"
                continue
            it, is_ = pick_pair(tops[j], sides[j], v["top"].view, v["side"].view, d.front_box, scene.camera, cam_from_table)
            t_box, t_conf = (tops[j][0][it], float(tops[j][2][it])) if it >= 0 else (None, 0.0)
            s_box, s_conf = (sides[j][0][is_], float(sides[j][2][is_])) if is_ >= 0 else (None, 0.0)
            if t_box is None and len(tops[j][2]):
                t_box, _, t_conf = _best(tops[j])
            if s_box is None and len(sides[j][2]):
                s_box, _, s_conf = _best(sides[j])
            j += 1
            st[4] += view_votes(tops[j - 1], t_box, len(model.classes), obb=True)     # class votes
            st[4] += view_votes(sides[j - 1], s_box, len(model.classes), obb=False)
            if t_box is None or s_box is None:
                d.stop = f"no {'top' if t_box is None else 'side'} view detection at level {level}"
                continue
            box = lift_box(t_box, s_box, v["top"].view, v["side"].view, table_snap_m=TABLE_SNAP_M)
            d.view_conf[f"L{level}"] = {"top": t_conf, "side": s_conf}
            prev = st[3]
            st[3] = box
            d.box_table = box
            if prev is not None:
                iou = box_iou_3d(([prev.center], [prev.size], [prev.R]), ([box.center], [box.size], [box.R]))[0, 0]
                if iou > iou_stop:
                    d.stop = "converged"
        for st in active:
            if not st[0].stop and st[0].levels >= max_levels:
                st[0].stop = "max_levels"
        if level < max_levels:                        # duplicates stop before the next level
            live = [st for st in active if not st[0].stop and st[3] is not None]
            pos = {id(d): i for i, d in enumerate(dets)}       # by identity: Detection holds arrays
            for old, d in zip(dets, suppress_duplicates(dets, among=[pos[id(st[0])] for st in live]), strict=True):
                if d is not old:                          # the recursion's own records take the stop
                    old.box_table, old.points_table, old.stop = None, None, d.stop
            for st in live:
                if st[0].box_table is None:
                    st[3] = None
    for d, pts, _, box, votes in state:
        if box is not None and refine:
            box = refine_with_points(box, pts)
        # the class is the one with the most confidence summed over the front view and every
        # level's top and side views (the cross views see shape, the front view colour), weighed
        # by how well the box's metric size fits each class's training sizes
        prior = model.size_prior if use_size_prior else {}
        d.category = voted_class(model, votes, box.size if box is not None else None, prior)
        d.votes = np.asarray(votes, float).copy()
        if box is not None:
            d.box_table = box
            keep = points_in_boxes(pts, [box.center], [box.size], [box.R], margin=0.005)[:, 0]
            d.points_table = pts[keep]
            if d.stop not in ("converged", "max_levels"):
                d.stop = d.stop or "max_levels"
    for d in dets:                                    # a failed later level keeps the last good box
        if d.box_table is None and not d.stop:
            d.stop = "not lifted"
    return keep_rule(dets, "lifting")


def detections_to_json(dets: list[Detection], table_from_cam: np.ndarray) -> dict:
    """JSON of detections (``schemas/boxes/README.md``): boxes in the table and camera frames
    (metres), class, confidence, source, how far to trust each box (``boxed_by``, ``support``,
    ``n_points``) and why a detection has no box."""
    cam_from_table = invert_rigid(table_from_cam)
    objs = []
    for i, d in enumerate(dets):
        o = {"id": i + 1, "category": d.category, "confidence": d.confidence, "front_box_px": d.front_box.tolist(),
             "levels": d.levels, "stop": d.stop, "view_conf": d.view_conf, "source": d.source}
        if d.box_table is not None:
            o["box_table"] = d.box_table.to_dict()
            o["box_cam"] = d.box_table.transformed(cam_from_table).to_dict()
            o["n_points"] = int(len(d.points_table)) if d.points_table is not None else 0
            o["boxed_by"] = "points" if d.source == "blob" else "network"
            o["support"] = None if d.support is None else round(float(d.support), 4)
        objs.append(o)
    return {"schema_version": "1.0.0", "frame_note": "box_table: table frame (z up); box_cam: OpenCV camera frame; metres",
            "table_from_cam": np.asarray(table_from_cam).tolist(), "objects": objs}
