"""A point proposal whose box fits no class's size loses it (pass ``unsized``): a proposal has no
front detection behind it, and a shape no class has is a piece of something (a mug's handle left
outside the mug's box, classed a screw).

Changes: box and points of each point proposal (``source`` "points") whose final box fits its
class's sizes worse than ``PROPOSAL_MIN_SIZE_LL`` (``vote.size_log_likelihood``); ``stop`` says
why. Does nothing without a size prior, for a class without one, or for front detections and
``unknown:`` boxes. Measured (docs/rcv.md, step 9, with the 80-pixel blobs): on seeds 101 / 202 /
303 the proposals matching no object went 4 -> 0, RCV-box top-5 M x beta 0.610 / 0.608 / 0.643 ->
0.610 / 0.608 / 0.655.
"""

from __future__ import annotations

from dataclasses import replace

#: a proposal's final box must fit its class's sizes at least this well (``size_log_likelihood``):
#: a proposal has no front detection behind it, and what fits no class is a piece of something
#: (a mug's handle left outside its box, boxed 0.099 x 0.015 x 0.061 and classed a screw). On
#: seeds 101 / 202 / 303 every proposal matching no object (IoU < 0.1; 11) scored -6.0 or less,
#: every one matching its object (IoU >= 0.25; 16) -1.8 or more
PROPOSAL_MIN_SIZE_LL = -4.0


def unsized(dets: list, ctx) -> list:
    """The pass: a new detection without box (``stop`` says why) for each point proposal (``source`` "points")
    whose final box fits its class's sizes worse than ``PROPOSAL_MIN_SIZE_LL``
    (``size_log_likelihood``; table frame, metres). Front detections keep theirs: the front
    detector saw them. Without a size prior nothing changes."""
    from goalgrasp_data.rcv.passes.vote import size_log_likelihood

    prior = ctx.model.size_prior if ctx.model is not None else {}
    out = list(dets)
    if not prior:
        return out
    for i, d in enumerate(dets):
        if d.source != "points" or d.box_table is None or d.category not in prior:
            continue
        ll = float(size_log_likelihood(d.box_table.size, prior, [d.category])[0])
        if ll < PROPOSAL_MIN_SIZE_LL:
            out[i] = replace(d, box_table=None, points_table=None,
                             stop=(f"a point proposal whose box fits no {d.category}'s size (log-likelihood {ll:.1f} < "
                                   f"{PROPOSAL_MIN_SIZE_LL})"))
    return out
