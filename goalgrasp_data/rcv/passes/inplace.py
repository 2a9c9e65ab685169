"""The older in-place forms of the passes, kept for callers that fit their own detections
(``grasp.sources.objects_from_visible``: instance masks, no network) and re-exported by
``rcv.detect`` under their old names. Each runs the pure pass and writes the new detections' fields
back into the ones it was given (the list keeps its length and order); the pure forms are the
passes themselves (``rcv.passes.<module>``). Not a pass: no list runs these."""

from __future__ import annotations


def _write_back(dets: list, new: list) -> list:
    """Write each new detection's fields into the one at its place in ``dets``; returns ``dets``."""
    for d, n in zip(dets, new, strict=True):
        if n is not d:
            d.__dict__.update(n.__dict__)
    return dets


def _ctx(model, scene, table_from_cam):
    from goalgrasp_data.rcv.passes import Context

    return Context(scene, model, table_from_cam)


def ground_hidden_bottoms(dets: list, model, scene, table_from_cam) -> None:
    """``rcv.passes.ground.ground``, in place."""
    from goalgrasp_data.rcv.passes.ground import ground

    _write_back(dets, ground(dets, _ctx(model, scene, table_from_cam)))


def drop_unsized_proposals(dets: list, model) -> None:
    """``rcv.passes.unsized.unsized``, in place."""
    from goalgrasp_data.rcv.passes.unsized import unsized

    _write_back(dets, unsized(dets, _ctx(model, None, None)))


def fit_bars(dets: list, model, scene=None, table_from_cam=None, merge: bool = True) -> None:
    """``rcv.passes.bars.fit_bars`` then, with ``scene`` and ``merge``, ``merge_bars``, in place, with
    the rule (``keep_rule``) after the bar fits."""
    from goalgrasp_data.rcv.passes import keep_rule
    from goalgrasp_data.rcv.passes.bars import fit_bars as fit, merge_bars

    ctx = _ctx(model, scene, table_from_cam)
    new = keep_rule(fit(dets, ctx), "bar fits")
    if scene is not None and merge:
        new = merge_bars(new, ctx)
    _write_back(dets, new)


def merge_split_bars(dets: list, model, limits: dict, scene, table_from_cam, scene_pts=None) -> None:
    """``rcv.passes.bars.merge_split_bars``, in place."""
    from goalgrasp_data.rcv.passes.bars import merge_split_bars as merge

    _write_back(dets, merge(dets, model, limits, scene, table_from_cam, scene_pts))


def fit_round_bodies(dets: list, model, scene=None, table_from_cam=None, merge_bars: bool = True) -> None:
    """The bars (``fit_bars``, ``merge`` = ``merge_bars``) then ``rcv.passes.round.fit_round``, in
    place. Measured: see ``rcv.passes.bars`` and ``rcv.passes.round``."""
    from goalgrasp_data.rcv.passes.round import fit_round

    fit_bars(dets, model, scene, table_from_cam, merge=merge_bars)
    _write_back(dets, fit_round(dets, _ctx(model, scene, table_from_cam)))
