"""RCV after the network: named passes over the detections, run in one declared order.

A pass is a function ``(detections, context) -> detections`` that returns new ``Detection``
objects where it changes one (``dataclasses.replace``) and leaves the list it was given alone.
``run_passes`` runs a list of ``(name, pass)`` pairs and, between passes, enforces the one rule
every pass and every caller may rely on (``keep_rule``): a detection either has a box holding the
depth points it explains, or has no box and a ``stop`` reason.

``Context`` holds what the passes read: the scene, the model, ``table_from_cam`` (4, 4; camera
frame -> table frame, metres, z up) and, computed once when a pass first asks, the capture's
points in the table frame and the table's visible extent.

The passes here are those added for real captures (issue "Real captures, not renders"):
``on_the_table`` (``rcv.passes.table``), ``unknown_blobs`` (``rcv.passes.unknown``),
``no_fragments`` (``rcv.passes.fragments``), ``trust`` and ``on_nothing`` (``rcv.passes.trust``). ``AFTER_NETWORK`` is mode 1's list (``rcv.detect.detect_scene``),
``AFTER_TARGET`` mode 2's (``detect_target``: its other objects are neighbour boxes already).
An ablation is one argument: ``run_passes(dets, ctx, without=("unknown_blobs",))``.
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
    def table(self):
        """The table's visible extent (``rcv.passes.table.TableExtent``), or None where too little
        of the table is seen to say (then no box is dropped for lying beyond it)."""
        from goalgrasp_data.rcv.passes.table import table_extent

        return table_extent(self)


def keep_rule(dets: list, after: str) -> list:
    """The rule between passes: a detection whose box holds no depth points (``points_table``
    None or empty) or has a size that is not finite and positive keeps no box; its ``stop`` says
    so, after which pass, and what it said before. Returns a new list (changed detections are
    copies)."""
    out = []
    for d in dets:
        b = d.box_table
        bad = b is not None and (d.points_table is None or len(d.points_table) == 0
                                 or not np.all(np.isfinite(b.size)) or not np.all(b.size > 0))
        if bad:
            d = replace(d, box_table=None, points_table=None,
                        stop=f"its box holds no depth points after {after}" + (f" (was: {d.stop})" if d.stop else ""))
        elif b is None and not d.stop:
            d = replace(d, stop=f"no box after {after}")
        out.append(d)
    return out


def run_passes(dets: list, ctx: Context, passes=None, without=()) -> list:
    """Run ``passes`` (``(name, function)`` pairs; default ``AFTER_NETWORK``) in order, leaving
    out those named in ``without``, with ``keep_rule`` after each. Returns the new list."""
    passes = AFTER_NETWORK if passes is None else passes
    unknown = set(without) - {n for n, _ in passes}
    if unknown:
        raise ValueError(f"no pass named {sorted(unknown)}; the passes are {[n for n, _ in passes]}")
    dets = keep_rule(list(dets), "the network stage")
    for name, fn in passes:
        if name in without:
            continue
        dets = keep_rule(fn(dets, ctx), name)
    return dets


def _passes():
    from goalgrasp_data.rcv.passes.fragments import no_fragments
    from goalgrasp_data.rcv.passes.table import on_the_table
    from goalgrasp_data.rcv.passes.trust import on_nothing, trust
    from goalgrasp_data.rcv.passes.unknown import unknown_blobs

    return ([("on_the_table", on_the_table), ("unknown_blobs", unknown_blobs), ("no_fragments", no_fragments),
             ("trust", trust), ("on_nothing", on_nothing)],
            [("on_the_table", on_the_table), ("no_fragments", no_fragments), ("trust", trust),
             ("on_nothing", on_nothing)])


AFTER_NETWORK, AFTER_TARGET = _passes()
