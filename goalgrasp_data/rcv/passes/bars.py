"""Thin objects lying on the table boxed along the line their points show (pass ``fit_bars``),
and one bar seen in two parts boxed once (pass ``merge_bars``). Table frame, metres.

``fit_bars`` changes ``box_table``, ``points_table`` (the scene's points in the new box) and, for
a detection of another class whose points make a bar as thin as a bar class allows and whose
vote with the bar's size a bar class wins, ``category``. Does nothing without a tool class in the
catalogue (``RCVModel.bar_classes``) with a size prior, or for a box whose points make no bar.
Measured (docs/rcv.md, step 11 *Bars*): held-out objects >= 90 % visible 0.727 -> 0.782 mean IoU
(seed 999), 0.771 -> 0.802 (seed 996); ``eval-grasps --boxes rcv`` top-5 M x beta 0.592 / 0.610 /
0.619 -> 0.613 / 0.619 / 0.634 (seeds 101 / 202 / 303).

``merge_bars`` changes two boxes of one bar class into one: the more confident takes the box
along their union, the other loses its box (``stop`` says where the box it joined lies). Does
nothing where no two bars of a class line up over a hidden gap. Measured (docs/rcv.md, step 11,
*A bar seen in two parts*): seed 202 scene 14's screw 0.453 -> 0.633, seed 202 occluded targets
0.446 -> 0.459, top-5 M x beta 0.608 -> 0.609; seeds 101 and 303 and the held-out ``rcv eval``
sets unchanged.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from goalgrasp_data.geometry.box3d import Box3D, points_in_boxes

#: a bar's fit may be this many standard deviations of its class's log size longer or wider
#: than the class's mean (plus ``BAR_WIDTH_NOISE_M`` across: depth noise at a pen's edges)
BAR_SIZE_STD = 2.0
BAR_WIDTH_NOISE_M = 0.004


def _bar_limits(prior: dict) -> tuple[float, float]:
    """(max_length, max_width) metres of a bar class's fitted box from its size prior."""
    m, sd = np.asarray(prior["log_mean"], float), np.asarray(prior.get("log_std", [0.0] * 3), float)
    top = np.exp(m + BAR_SIZE_STD * sd)
    return float(top[0]), float(top[1] + BAR_WIDTH_NOISE_M)


def bar_limits(model) -> dict:
    """{bar class: (max length, max width)} metres of ``model``'s tool classes with a size prior
    ({} without a model)."""
    if model is None:
        return {}
    return {c: _bar_limits(model.size_prior[c]) for c in model.bar_classes if c in model.size_prior}


def fit_bars(dets: list, ctx) -> list:
    """The pass ``fit_bars``: each detection that is a thin object lying on the table boxed along
    the line its points show (``geometry.box_fit.fit_bar``). A detection of a bar class
    (``model.bar_classes``) whose points make a bar within its class's limits (``_bar_limits``)
    takes the bar's box; one of another class whose points make a bar as thin as a bar class
    allows is voted again with the bar's size (``vote.class_scores``) and, where a bar class wins,
    takes that class and the box. With a scene (``ctx.scene``) the bar grows along its line over
    the scene's points to its class's length (a pen boxed 0.10 m long of its 0.16 m), and the
    detection's points become the scene's points in the new box (``_take_bar``). Returns a new
    list; a detection that changes is a new one."""
    return _fit_bars(dets, ctx.model, ctx.scene, ctx.table_from_cam, _ScenePoints(ctx))


def merge_bars(dets: list, ctx) -> list:
    """The pass ``merge_bars``: ``merge_split_bars`` with ``ctx``'s scene; nothing without one."""
    limits = bar_limits(ctx.model)
    if ctx.scene is None or not limits:
        return list(dets)
    return merge_split_bars(dets, ctx.model, limits, ctx.scene, ctx.table_from_cam, _ScenePoints(ctx))


class _ScenePoints:
    """The scene's points above the table (table frame, metres), taken once when first asked:
    from the context's cloud (``Context.above_table``), or None without a scene; an array as is."""

    def __init__(self, src):
        self.src, self._pts = src, None

    def __call__(self):
        if self._pts is None:
            if isinstance(self.src, np.ndarray):
                self._pts = self.src
            elif self.src is not None and self.src.scene is not None:
                self._pts = self.src.above_table
        return self._pts


def _fit_bars(dets, model, scene, table_from_cam, scene_pts) -> list:
    """``fit_bars`` on explicit arguments; ``scene_pts()`` gives the scene's points above the
    table (or None: no scene)."""
    from goalgrasp_data.geometry.box_fit import fit_bar
    from goalgrasp_data.rcv.passes.vote import voted_class

    out = list(dets)
    limits = bar_limits(model)
    if not limits:
        return out
    widest = max(w for _, w in limits.values())
    for k, d in enumerate(dets):
        if d.box_table is None or d.points_table is None:
            continue
        is_bar = d.category in limits
        if not is_bar and (d.votes is None or not model.size_prior):
            continue
        pts = scene_pts() if scene is not None else None
        length, width = limits[d.category] if is_bar else (max(v for v, _ in limits.values()), widest)
        fit, info = fit_bar(d.box_table, d.points_table, pts, length, width)
        if not info["fitted"]:
            continue
        if not is_bar:
            best = voted_class(model, d.votes, fit.size)
            if best not in limits or fit.size[1] > limits[best][1] or fit.size[0] > limits[best][0]:
                continue
            d = replace(d, category=best)
        out[k] = _take_bar(d, fit, pts, model, scene, table_from_cam)
    return out


def _take_bar(d, fit: Box3D, scene_pts, model, scene, table_from_cam):
    """A new detection: ``d`` with the bar box ``fit`` (table frame, metres): its points become
    the scene's points ``scene_pts`` (table frame) in the box (5 mm margin, as the network stage
    takes them), a round bar takes a lying cylinder's cross-section, and with ``scene`` and
    ``table_from_cam`` (4, 4) a hidden end grows by the class's length."""
    from goalgrasp_data.geometry.round_fit import fit_round_box
    from goalgrasp_data.rcv.passes.complete import complete_hidden
    from goalgrasp_data.rcv.passes.vote import class_mean_sorted

    pts = d.points_table
    if scene_pts is not None:
        keep = points_in_boxes(scene_pts, [fit.center], [fit.size], [fit.R], margin=0.005)[:, 0]
        pts = scene_pts[keep]
    # a round bar (a pen) then takes its cross-section from a lying cylinder's fit: its seen
    # points lean to the camera's side, 1-2 mm off its axis; a screw's head makes the fit refuse
    cyl, cinfo = fit_round_box(fit, pts, "cylinder")
    box = cyl if cinfo["fitted"] and cinfo.get("axis") == 0 else fit
    if scene is not None:
        # a bar cut by an occluder grows by its class's length where the camera cannot see,
        # as the detector's amodal box had (a half-hidden screw: 0.056 m of its 0.097 seen)
        box = complete_hidden(box, class_mean_sorted(model, d.category), scene, table_from_cam, order=[0, 1, 2])
    return replace(d, box_table=box, points_table=pts)


#: two bar boxes of one class are one bar split by an occluder when their axes differ by at most
#: this many degrees (a short part's axis is uncertain: a part 2.5 times as long as wide, the least
#: a bar fit takes, leaves 22 degrees), the shorter's centre lies within the class's width of the
#: longer's line, they reach no longer than the class's length together, and the gap between them
#: is hidden
MERGE_BAR_ANGLE_DEG = 30.0
#: percentiles of a part's points along the line that give its seen ends
MERGE_EXTENT_PCT = (1.0, 99.0)
#: samples per centimetre along the gap between two parts of a bar (``merge_split_bars``)
MERGE_GAP_SAMPLES_PER_CM = 4


def _bar_axis(b: Box3D) -> np.ndarray:
    """The unit long axis (2,) in the table plane of a lying bar's box (table frame)."""
    a = b.R[:2, int(np.argmax(b.size[:2]))]
    return a / max(np.linalg.norm(a), 1e-12)


def merge_split_bars(dets: list, model, limits: dict, scene, table_from_cam: np.ndarray, scene_pts=None) -> list:
    """One bar seen in two parts is boxed as one (table frame, metres); returns a new list. A pen or screw
    lying behind a narrower object shows its two ends, and RCV lifts each as a short bar of the
    same class (seed 202 scene 14: a screw 86 mm long, its middle hidden by a jar, boxed twice,
    26 degrees apart, one box grown 26 mm past the tip). Two boxes of one bar class (``limits``:
    class -> (max length, max width), ``_bar_limits``) are merged when their axes are within
    ``MERGE_BAR_ANGLE_DEG``, the shorter's centre lies within the class's width of the longer's
    line, their seen points span no more than the class's length along it, and the gap between
    them along the line, sampled at half the bars' height, is hidden by a nearer surface
    (``_hidden_share`` at least ``COMPLETE_HIDDEN_SHARE``; no gap: they overlap). The union of
    their points is boxed again along its line (``fit_bar``, gaps allowed), the more confident
    detection takes the box (``_take_bar``) and the other loses its box (``stop`` says where the
    box it joined lies).
    ``scene_pts``: the scene's points above the table (table frame, an array, or a callable giving
    them), taken from the scene when None."""
    from goalgrasp_data.geometry.box_fit import fit_bar
    from goalgrasp_data.rcv.passes.complete import COMPLETE_HIDDEN_SHARE, _hidden_share

    if not callable(scene_pts):
        scene_pts = _ScenePoints(scene_pts if scene_pts is not None else _SceneOnly(scene, table_from_cam))
    dets = list(dets)

    bars = [i for i, d in enumerate(dets) if d.box_table is not None and d.points_table is not None
            and d.category in limits and d.box_table.size[2] < min(d.box_table.size[:2].max(), limits[d.category][1])]
    cos_max = np.cos(np.radians(MERGE_BAR_ANGLE_DEG))
    for a, i in enumerate(bars):
        for j in bars[a + 1:]:
            di, dj = dets[i], dets[j]
            if di.box_table is None or dj.box_table is None or di.category != dj.category:
                continue
            length, width = limits[di.category]
            bi, bj, pi, pj = di.box_table, dj.box_table, di.points_table, dj.points_table
            if bj.size.max() > bi.size.max():            # the longer part's line is the bar's
                bi, bj, pi, pj = bj, bi, pj, pi
            ax, aj = _bar_axis(bi), _bar_axis(bj)
            if abs(ax @ aj) < cos_max:
                continue
            nrm = np.array([-ax[1], ax[0]])
            if abs((bj.center[:2] - bi.center[:2]) @ nrm) > width:
                continue
            # each part's seen extent along the line (its box may have grown into hidden space)
            lo_i, hi_i = np.percentile((pi[:, :2] - bi.center[:2]) @ ax, MERGE_EXTENT_PCT)
            lo_j, hi_j = np.percentile((pj[:, :2] - bi.center[:2]) @ ax, MERGE_EXTENT_PCT)
            if max(hi_i, hi_j) - min(lo_i, lo_j) > length:
                continue
            gap0, gap1 = (hi_i, lo_j) if lo_j > hi_i else (hi_j, lo_i)
            if gap1 > gap0:                           # a gap: it must be hidden space
                n = max(int(np.ceil((gap1 - gap0) * 100 * MERGE_GAP_SAMPLES_PER_CM)), 2)
                t = np.linspace(gap0, gap1, n)
                side = (0.5 * (bi.center[:2] + bj.center[:2]) - bi.center[:2]) @ nrm
                xy = bi.center[:2] + np.outer(t, ax) + side * nrm
                z = 0.25 * (bi.size[2] + bj.size[2])
                samples = np.c_[xy, np.full(n, z)][None]
                if _hidden_share(samples, scene, table_from_cam)[0] < COMPLETE_HIDDEN_SHARE:
                    continue
            keep, drop = (i, j) if di.confidence >= dj.confidence else (j, i)
            pts = scene_pts()
            union = np.concatenate([di.points_table, dj.points_table])
            fit, info = fit_bar(dets[keep].box_table, union, pts, length, width, min_fill=0.0)
            if not info["fitted"] or fit.size.max() > length:
                continue
            dets[keep] = _take_bar(dets[keep], fit, pts, model, scene, table_from_cam)
            x, y = dets[keep].box_table.center[:2]
            dets[drop] = replace(dets[drop], box_table=None, points_table=None,
                                 stop=(f"merged into the more confident {dets[keep].category} box at ({x:.3f}, "
                                       f"{y:.3f}) m (table frame): one bar seen in two parts"))
    return dets


class _SceneOnly:
    """A scene and its ``table_from_cam`` where no context is given: its points above the table."""

    def __init__(self, scene, table_from_cam):
        self.scene, self.table_from_cam = scene, table_from_cam

    @property
    def above_table(self):
        from goalgrasp_data.rcv.passes import Context

        return Context(self.scene, None, self.table_from_cam).above_table
