"""The passes after RCV's network stage (``rcv.passes``), each on its own: seeded random
detections (0, 1, 2 or many points, boxes of zero, tiny and huge size, every class, every source,
with and without votes) on a real capture, the same with no depth reading, and one of the bare
table. No pass raises, none edits the detections it is given, and every output, once the rule
between passes (``keep_rule``) ran, has a box with points or no box and a stop reason."""

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from goalgrasp_data.geometry.box3d import Box3D
from goalgrasp_data.rcv.detect import Detection, RCVModel, detect_scene
from goalgrasp_data.rcv.passes import (AFTER_NETWORK, AFTER_TARGET, NETWORK_OPTIONS, TARGET_LIFTED, TARGET_PROPOSALS,
                                       Context, check_without, keep_rule, run_passes)

REAL = Path(__file__).resolve().parent / "data" / "real" / "6dof_blue_mug"
LISTS = (AFTER_NETWORK, TARGET_LIFTED, TARGET_PROPOSALS, AFTER_TARGET)
#: every pass once, by name (``complete`` of ``TARGET_PROPOSALS`` is the proposals' own)
PASSES = list({f"{n}:{fn.__name__}": (n, fn) for lst in LISTS for n, fn in lst}.values())


@pytest.fixture(scope="module")
def model():
    return RCVModel()


@pytest.fixture(scope="module")
def captures():
    """A real capture (tests/data/real, its fitted plane), the same with no depth reading at all,
    and one of the bare table (every pixel's ray meets the plane z = 0 of the table frame)."""
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.scene.points import table_from_cam_of

    scene = read_capture(REAL)
    T = table_from_cam_of(scene)
    scene = dataclasses.replace(scene, camera=scene.camera.with_table(T))
    empty = dataclasses.replace(scene, depth=np.zeros_like(scene.depth))
    H, W = scene.depth.shape
    K = scene.camera.K
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    dz = rays @ T[2, :3]                                 # table z per metre of camera z along each ray
    ok = np.abs(dz) > 1e-9
    z = np.where(ok, -T[2, 3] / np.where(ok, dz, 1.0), 0.0)
    bare = dataclasses.replace(scene, depth=np.where((z > 0) & (z < 5), z, 0.0).astype(np.float32))
    return {"real capture": scene, "empty": empty, "bare table": bare}


def _random_detections(rng, model, names) -> list:
    dets = []
    for _ in range(int(rng.integers(0, 7))):
        size = rng.choice([0.0, 1e-4, 0.012, 0.05, 0.2, 3.0, 50.0], 3)
        yaw = float(rng.uniform(-np.pi, np.pi))
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
        centre = np.r_[rng.uniform(-0.4, 0.4, 2), rng.choice([0.0, 0.5, 1.0]) * size[2] + rng.uniform(0, 0.05)]
        box = None if rng.random() < 0.15 else Box3D.trusted(centre, size, R)
        k = int(rng.choice([0, 1, 2, 3, 25, 400]))
        if rng.random() < 0.15:
            pts = None
        elif box is not None and rng.random() < 0.7:            # points in and around the box
            pts = centre + (rng.uniform(-0.6, 0.6, (k, 3)) * np.maximum(size, 1e-3)) @ R.T
        else:
            pts = rng.uniform(-0.3, 0.3, (k, 3))
        votes = None if rng.random() < 0.3 else rng.uniform(0, 1, len(model.classes))
        dets.append(Detection(str(rng.choice(names)), float(rng.uniform(0, 1)), rng.uniform(0, 600, 4), box, pts,
                              levels=int(rng.integers(0, 3)), stop=str(rng.choice(["", "max_levels", "converged"])),
                              source=str(rng.choice(["front", "points", "blob"])), votes=votes))
    return dets


def _snapshot(dets):
    return [{k: (v.copy() if isinstance(v, np.ndarray) else copy.deepcopy(v)) for k, v in vars(d).items()}
            for d in dets]


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape and \
            np.array_equal(a, b, equal_nan=True)
    if isinstance(a, Box3D) or isinstance(b, Box3D):
        return isinstance(a, Box3D) and isinstance(b, Box3D) and all(
            np.array_equal(x, y) for x, y in ((a.center, b.center), (a.size, b.size), (a.R, b.R)))
    return a == b


def _keeps_rule(out) -> None:
    for d in out:
        if d.box_table is not None:
            assert d.points_table is not None and len(d.points_table) > 0
            assert np.all(np.isfinite(d.box_table.size)) and np.all(d.box_table.size > 0)
        else:
            assert d.stop


#: the passes callers also run on their own lists, which the rule did not see (``rcv.detect``'s
#: older names, ``rcv.passes.inplace``: ``grasp.sources.objects_from_visible`` fits its own boxes)
DIRECT = {"duplicates", "explained", "ground", "complete", "fit_bars", "merge_bars", "fit_round", "unsized"}


def _check_pass(name, fn, model, captures, raw: bool, trials: int = 8):
    rng = np.random.default_rng(36)
    names = list(model.classes) + ["unknown:box", "unknown:cylinder", "not_a_class"]
    for trial in range(trials):
        for where, scene in captures.items():
            T = scene.camera.table_from_cam
            dets = _random_detections(rng, model, names)
            given = dets if raw else keep_rule(dets, "the test")
            before = _snapshot(given)
            ctx = Context(scene, model, T, extent=bool(trial % 2))
            try:
                out = fn(list(given), ctx)
            except Exception as e:                        # noqa: BLE001 - name the case
                raise AssertionError(f"pass {name} raised on the {where} (trial {trial}, "
                                     f"{'raw' if raw else 'ruled'} input): {type(e).__name__}: {e}") from e
            assert isinstance(out, list)
            if name != "unknown_blobs":
                assert len(out) == len(given)
            _keeps_rule(keep_rule(out, name))
            after = _snapshot(given)                       # the pass returned new detections
            for b, a in zip(before, after, strict=True):
                assert all(_same(b[k], a[k]) for k in b), (where, [k for k in b if not _same(b[k], a[k])])


@pytest.mark.parametrize("name,fn", PASSES, ids=[f"{n}-{fn.__name__}" for n, fn in PASSES])
def test_the_pass_survives_random_detections_and_keeps_the_rule(name, fn, model, captures):
    """Every pass alone, on 8 seeded random lists per capture as the rule hands them on (between
    passes, ``run_passes``: a box of zero size or without points has been taken away, with its
    stop; detections without a box, with 1 or 2 points, huge boxes reach the pass): it raises
    nothing, returns a list, leaves what it was given as it was, and its output keeps the rule
    once ``keep_rule`` ran. All but ``unknown_blobs`` (which adds) keep the list's length."""
    _check_pass(name, fn, model, captures, raw=False)


@pytest.mark.parametrize("name,fn", [p for p in PASSES if p[0] in DIRECT],
                         ids=[f"{n}-{fn.__name__}" for n, fn in PASSES if n in DIRECT])
def test_the_pass_also_takes_a_list_the_rule_did_not_see(name, fn, model, captures):
    """The same with the lists as generated: boxes of zero size, boxes without points, no stop."""
    _check_pass(name, fn, model, captures, raw=True)


def test_every_list_keeps_the_rule(model, captures):
    rng = np.random.default_rng(37)
    names = list(model.classes) + ["unknown:box"]
    for _ in range(4):
        for scene in captures.values():
            dets = _random_detections(rng, model, names)
            for lst in LISTS:
                _keeps_rule(run_passes(dets, Context(scene, model, scene.camera.table_from_cam), lst))


def test_the_lists_and_without(model, captures):
    names = [n for n, _ in AFTER_NETWORK]
    assert names == ["duplicates", "ground", "complete", "fit_bars", "merge_bars", "fit_round", "unsized", "explained",
                     "on_the_table", "unknown_blobs", "no_fragments", "trust", "on_nothing"]
    assert [n for n, _ in TARGET_LIFTED] == names[:3]
    assert [n for n, _ in AFTER_TARGET] == [n for n in names[3:] if n not in ("explained", "unknown_blobs")]
    assert check_without(("refine", "complete")) == ("refine", "complete")
    assert set(NETWORK_OPTIONS) == {"refine", "size_prior", "proposals"}
    with pytest.raises(ValueError, match="no pass named"):
        check_without(("fit_rounds",))
    scene = captures["real capture"]
    with pytest.raises(ValueError, match="no pass named"):
        detect_scene(scene, model, scene.camera.table_from_cam, without=("nothing",))


def test_an_empty_list_through_every_list_is_empty_or_unknown_blobs(model, captures):
    for where, scene in captures.items():
        for lst in LISTS:
            out = run_passes([], Context(scene, model, scene.camera.table_from_cam), lst)
            assert all(d.source == "blob" for d in out), where
            if where != "real capture":
                assert out == [], where
