"""RCV after the network: named passes over the detections, run in one declared order.

A pass is a function ``(detections, context) -> detections`` that returns new ``Detection``
objects where it changes one (``dataclasses.replace``) and leaves the list it was given alone.
``run_passes`` runs a list of ``(name, pass)`` pairs and, between passes, enforces the one rule
every pass and every caller may rely on (``keep_rule``): a detection either has a box holding the
depth points it explains, or has no box and a ``stop`` reason.

``Context`` holds what the passes read: the scene, the model, ``table_from_cam`` (4, 4; camera
frame -> table frame, metres, z up) and, computed once when a pass first asks, the capture's
points in the table frame (``cloud``, ``full_cloud``, ``above_table``) and the table's visible
extent.

The lists (each pass's module says what it changes, when it does nothing and what it measured):
``AFTER_NETWORK`` is mode 1's (``rcv.detect.detect_scene``); mode 2 (``detect_target``) runs
``TARGET_LIFTED`` on the target's lifted boxes (before the other objects' blobs are cut by
them), ``TARGET_PROPOSALS`` once the blobs the classifier ranks as the target are lifted, and
``AFTER_TARGET`` on all (its other objects are neighbour boxes, so it has no ``explained`` and no
``unknown_blobs``). An ablation is one argument, ``without=(name, ...)``, which also takes the
network stage's own options (``NETWORK_OPTIONS``: ``refine``, ``size_prior``, ``proposals``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

#: points are taken on every CLOUD_STRIDE-th row and column for the scene-wide measures (the
#: table's extent); a box's own points are taken at full resolution
CLOUD_STRIDE = 2


@dataclass(eq=False)
class Context:
    """What every pass reads. ``scene`` (``scene.model.Scene``: depth in metres, camera K);
    ``model`` (``rcv.detect.RCVModel``); ``table_from_cam`` (4, 4) metres; ``extent`` False turns
    the table-extent rule off (a workspace given by the user is the extent then: the scene's depth
    outside it is already 0, ``rcv.workspace``)."""

    scene: object
    model: object
    table_from_cam: np.ndarray
    extent: bool = True
    notes: dict = field(default_factory=dict)

    @cached_property
    def cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """``(points (n, 3) table frame metres, pixels (n, 2) (u, v))`` of every
        ``CLOUD_STRIDE``-th valid depth pixel."""
        return self._cloud(CLOUD_STRIDE)

    @cached_property
    def full_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """As ``cloud``, every valid pixel."""
        return self._cloud(1)

    def _cloud(self, stride: int):
        from goalgrasp_data.geometry.pointcloud import backproject
        from goalgrasp_data.geometry.transforms import transform_points

        pts, px = backproject(self.scene.depth, self.scene.camera.K, stride=stride)
        return transform_points(np.asarray(self.table_from_cam, float), pts), px

    @cached_property
    def above_table(self) -> np.ndarray:
        """The ``full_cloud``'s points (n, 3) higher than the table's fringe
        (``rcv.labels.TABLE_CLEAR_M``), as the detections' own points are taken."""
        from goalgrasp_data.rcv.labels import TABLE_CLEAR_M

        pts = self.full_cloud[0]
        return pts[pts[:, 2] >= TABLE_CLEAR_M]

    @cached_property
    def table(self):
        """The table's visible extent (``rcv.passes.table.TableExtent``), or None where too little
        of the table is seen to say (then no box is dropped for lying beyond it)."""
        from goalgrasp_data.rcv.passes.table import table_extent

        return table_extent(self)


def boxed(d) -> bool:
    """Whether detection ``d`` has a box the rule keeps: a finite size above 0 on every side, and
    depth points (``points_table``, n > 0). ``keep_rule`` takes every other box away; a pass given
    a list the rule did not see (a caller's own) leaves such a box to it."""
    b = d.box_table
    return (b is not None and d.points_table is not None and len(d.points_table) > 0
            and bool(np.all(np.isfinite(b.size))) and bool(np.all(b.size > 0)))


def keep_rule(dets: list, after: str) -> list:
    """The rule between passes: a detection whose box holds no depth points (``points_table``
    None or empty) or has a size that is not finite and positive keeps no box; its ``stop`` says
    so, after which pass, and what it said before. Returns a new list (changed detections are
    copies)."""
    out = []
    for d in dets:
        b = d.box_table
        if b is not None and not boxed(d):
            d = replace(d, box_table=None, points_table=None,
                        stop=f"its box holds no depth points after {after}" + (f" (was: {d.stop})" if d.stop else ""))
        elif b is None and not d.stop:
            d = replace(d, stop=f"no box after {after}")
        out.append(d)
    return out


#: what ``without`` may also name: the network stage's own options (``rcv.detect``): the points
#: refinement of each lifted box, the size prior in its class vote, the second lift of the points
#: no box explains
NETWORK_OPTIONS = ("refine", "size_prior", "proposals")


def check_without(without, passes=()) -> tuple:
    """``without`` as a tuple; ``ValueError`` naming what is neither a pass (of the declared lists
    or of ``passes``) nor a network option."""
    without = (without,) if isinstance(without, str) else tuple(without)
    known = [n for lst in (AFTER_NETWORK, TARGET_LIFTED, TARGET_PROPOSALS, AFTER_TARGET, passes) for n, _ in lst]
    unknown = set(without) - set(known) - set(NETWORK_OPTIONS)
    if unknown:
        raise ValueError(f"no pass named {sorted(unknown)}; the passes are {list(dict.fromkeys(known))} "
                         f"and the network options {list(NETWORK_OPTIONS)}")
    return without


def run_passes(dets: list, ctx: Context, passes=None, without=()) -> list:
    """Run ``passes`` (``(name, function)`` pairs; default ``AFTER_NETWORK``) in order, leaving
    out those named in ``without`` (``check_without``; a name of another list or a network option
    is no error), with ``keep_rule`` after each. Returns the new list."""
    passes = AFTER_NETWORK if passes is None else passes
    without = check_without(without, passes)
    dets = keep_rule(list(dets), "the network stage")
    for name, fn in passes:
        if name in without:
            continue
        dets = keep_rule(fn(dets, ctx), name)
    return dets


def _passes():
    from goalgrasp_data.rcv.passes.bars import fit_bars, merge_bars
    from goalgrasp_data.rcv.passes.complete import complete, complete_proposals
    from goalgrasp_data.rcv.passes.duplicates import duplicates
    from goalgrasp_data.rcv.passes.explained import explained
    from goalgrasp_data.rcv.passes.fragments import no_fragments
    from goalgrasp_data.rcv.passes.ground import ground
    from goalgrasp_data.rcv.passes.round import fit_round
    from goalgrasp_data.rcv.passes.table import on_the_table
    from goalgrasp_data.rcv.passes.trust import on_nothing, trust
    from goalgrasp_data.rcv.passes.unknown import unknown_blobs
    from goalgrasp_data.rcv.passes.unsized import unsized

    geometry = [("fit_bars", fit_bars), ("merge_bars", merge_bars), ("fit_round", fit_round), ("unsized", unsized)]
    real = [("on_the_table", on_the_table), ("unknown_blobs", unknown_blobs), ("no_fragments", no_fragments),
            ("trust", trust), ("on_nothing", on_nothing)]
    lifted = [("duplicates", duplicates), ("ground", ground), ("complete", complete)]
    mode1 = lifted + geometry + [("explained", explained)] + real
    return (mode1, lifted, [("duplicates", duplicates), ("complete", complete_proposals)],
            geometry + [p for p in real if p[0] != "unknown_blobs"])


#: mode 1: every detection of the network stage
AFTER_NETWORK: list
#: mode 2, the target's lifted boxes before the neighbours' blobs are cut by them
TARGET_LIFTED: list
#: mode 2, once proposals were lifted from blobs the classifier ranks as the target (only then):
#: duplicates over all lifted boxes, and the proposals' completion
TARGET_PROPOSALS: list
#: mode 2, last: every lifted box
AFTER_TARGET: list
AFTER_NETWORK, TARGET_LIFTED, TARGET_PROPOSALS, AFTER_TARGET = _passes()
