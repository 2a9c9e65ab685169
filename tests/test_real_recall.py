"""Objects found on committed real captures (tests/data/real, hand labels in labels.json), scored
as ``benchmarks/real_recall.py`` scores them, with the shipped model: a floor that the passes for
real captures reach (``rcv.passes.unknown``: surfaces cut at depth jumps, walls peeled off;
``rcv.passes.fragments``: no box on a wall-sized or floating surface). Two captures, each with a
failure the passes fix, so the test takes seconds (the whole set: ``benchmarks/real_recall.py``,
docs/real_captures.md):

- ``6dof_cylinder``: the front detector's box of the can lies in the background (2D IoU 0.20),
  its 3D box on the can: the surface the box's points lie on gives it the can's image extent;
- ``arc_parallel_0``: a whisk lying against the tote's wall is one surface with the wall until the
  wall is peeled off; boxes on the tote's walls are dropped.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


@pytest.fixture(scope="module")
def scored():
    import real_recall

    with contextlib.redirect_stdout(sys.stderr):
        res = real_recall.evaluate(["6dof_cylinder", "arc_parallel_0"])
    return {r["capture"]: r for r in res["captures"]}


def test_a_box_in_the_background_takes_the_extent_of_the_surface_its_points_are_on(scored):
    r = scored["6dof_cylinder"]
    assert r["refused"] is None
    assert (r["found"], r["boxes"], r["stray"]) == (1, 1, 0), r["box_objects"]


def test_an_object_against_a_tote_wall_is_found_and_the_walls_get_no_box(scored):
    r = scored["arc_parallel_0"]
    assert r["found"] >= 2, r["box_objects"]          # the flashlight and the whisk
    assert r["stray"] <= 1 and r["boxes"] <= 5, r["box_objects"]   # 5 of 9 boxes were stray before
