"""A box floating over hidden space reaches down to the table (pass ``ground``): the side view
saw only what stood above a nearer object (a roll of tape behind a box, boxed as its top arc; a
tall can whose foot is hidden).

Changes: ``box_table`` (its bottom lowered to the table, the top kept) and ``category`` (voted
again with the new size, ``vote.voted_class``, where the detection has votes and the model a size
prior) of each box whose bottom is more than ``GROUND_MIN_GAP_M`` above the table over a gap at
least ``GROUND_HIDDEN_SHARE`` hidden behind a nearer surface with no other box in it. Does nothing
where no box floats, where the camera sees through the gap (something the boxes do not hold
carries the object) or where another box fills it (a support). Measured (docs/rcv.md, step 8,
with the completion): seeds 101 / 202 / 303 two cans 0.73 -> 0.92 and 0.86 -> 0.92 top-5 M x beta,
a half-hidden jar 0.59 -> 0.64; held out, seed 996 level.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from goalgrasp_data.geometry.box3d import points_in_boxes

#: a lifted box whose bottom is this far above the table (metres) may stand on hidden ground
GROUND_MIN_GAP_M = 0.015
#: share of the gap's samples that must lie behind a nearer surface: lower than
#: ``complete.COMPLETE_HIDDEN_SHARE``, as the object's own front face hides its body only
#: ``complete.COMPLETE_DEPTH_M`` behind it (the gap under a half-hidden box's cut top half:
#: 0.63-1.0 of its samples behind, tests/test_rcv_detect.py; a gap over the seen table: none)
GROUND_HIDDEN_SHARE = 0.6


def ground(dets: list, ctx) -> list:
    """The pass: lower to the table the bottom of each lifted box (table frame, metres) that
    floats more than ``GROUND_MIN_GAP_M`` above it over space the camera cannot see. The gap under
    the box is sampled (3 x 3 x 3 over its footprint and height); where at least
    ``GROUND_HIDDEN_SHARE`` of the samples lie behind a nearer surface
    (``complete._hidden_share``) and none lies inside another lifted box (a support: a stacked
    object, a bin around it), the box reaches down to the table and its class is voted again with
    the new size (``vote.class_scores``). Vectorised over the boxes (one projection). Returns a new
    list; a lowered detection is a new one."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box, stack_boxes
    from goalgrasp_data.rcv.passes.complete import _hidden_share
    from goalgrasp_data.rcv.passes.vote import voted_class

    out = list(dets)
    live = [i for i, d in enumerate(dets) if d.box_table is not None]
    if not live:
        return out
    bottom = np.array([dets[i].box_table.center[2] - 0.5 * dets[i].box_table.size[2] for i in live])
    todo = np.flatnonzero(bottom > GROUND_MIN_GAP_M)
    if not len(todo):
        return out
    g = np.linspace(0.15, 0.85, 3)
    u, v, t = (x.ravel() for x in np.meshgrid(g, g, g, indexing="ij"))
    c, sz, R = stack_boxes([dets[i].box_table for i in live])
    loc = np.zeros((len(todo), u.size, 3))                    # box frame, metres
    loc[:, :, 0] = (u - 0.5) * sz[todo, 0:1]
    loc[:, :, 1] = (v - 0.5) * sz[todo, 1:2]
    samples = c[todo, None, :] + np.einsum("kij,ksj->ksi", R[todo], loc)
    samples[:, :, 2] = t * bottom[todo, None]                 # between the table and the bottom
    share = _hidden_share(samples, ctx.scene, ctx.table_from_cam)
    occupied = points_in_boxes(samples.reshape(-1, 3), c, sz, R).reshape(len(todo), u.size, len(live))
    occupied[np.arange(len(todo)), :, todo] = False           # its own box does not reach there
    down = (share >= GROUND_HIDDEN_SHARE) & ~occupied.any(axis=(1, 2))
    model = ctx.model
    for k in todo[down]:
        d = dets[live[k]]
        b = d.box_table
        top = b.center[2] + 0.5 * b.size[2]
        box = canonical_yaw_box(np.array([b.center[0], b.center[1], 0.5 * top]), b.size[:2], top, b.yaw)
        revote = d.votes is not None and model is not None and model.size_prior
        cat = voted_class(model, d.votes, box.size) if revote else d.category
        out[live[k]] = replace(d, box_table=box, category=cat)
    return out
