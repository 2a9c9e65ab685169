"""Renders with what real rooms have (``synth.rooms``): each scene kind renders what it says, the
depth model's artefacts lie where a real sensor puts them, the support plane is recorded, and the
plane stage (``gg-data plane``) on these renders finds the support or refuses, never a floor or a
wall. Small images (320 x 288, the Kinect's field of view) and 1-2 objects keep it fast."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.synth.compose import SynthConfig, make_scene
from goalgrasp_data.synth.render import NoiseModel
from goalgrasp_data.synth.rooms import KINDS, DepthNoise, RoomConfig, room_config_of

SMALL = dict(width=320, height=288, fx=252.0, fy=252.0, cx=159.5, cy=143.5, multi_objects=(1, 2),
             mix=(("single", 1.0), ("multi", 1.0)))
OFF = DepthNoise(edge_holes_px=0, flying_prob=0.0, shadow_baseline_m=0.0, crop_px=(0, 0))


def cfg_of(kind, depth_noise=None, **kw):
    return SynthConfig(**dict(SMALL, **kw), room=RoomConfig(kinds=((kind, 1.0),), depth_noise=depth_noise))


def table_points(scene, depth=None):
    """Clean back-projected points (n, 3) in the table frame, and their pixels (n, 2) (u, v)."""
    from goalgrasp_data.geometry.pointcloud import backproject

    pts, pix = backproject(scene.depth if depth is None else depth, scene.camera.K)
    T = scene.camera.table_from_cam
    return pts @ T[:3, :3].T + T[:3, 3], pix


@pytest.fixture(scope="module")
def kinds(catalogue):
    """One small scene of each kind, the sensor's depth model on."""
    return {k: make_scene(catalogue, cfg_of(k, DepthNoise()), 5, 0) for k in KINDS}


@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_renders_what_it_says(kinds, kind):
    scene, meshes = kinds[kind]
    room = scene.gt.extra["room"]
    assert room["kind"] == kind and scene.rgb.shape == (288, 320, 3) and scene.depth.shape == (288, 320)
    assert 1 <= len(scene.gt.objects) <= (5 if kind == "shelf" else 2) and len(meshes) == len(scene.gt.objects)
    T = scene.camera.table_from_cam
    sp = room["support_plane"]                   # the support plane in the camera frame = z = 0 of the table frame
    assert np.allclose(sp["normal_cam"], T[2, :3], atol=1e-9) and sp["offset_m"] == pytest.approx(T[2, 3], abs=1e-9)
    assert room["support"] == {"table": "table top", "room": "table top", "textured": "table top",
                               "tote": "tote floor", "shelf": "shelf bin floor"}[kind]
    for o in scene.gt.objects:                  # every object stands on the support, in view
        assert o.box_table.center[2] - o.box_table.size[2] / 2 == pytest.approx(0.0, abs=1e-9)
        assert o.visible_px > 0
    P, _ = table_points(scene)
    on_support = np.abs(P[:, 2]) < 0.005
    axis_down = -T[:3, 2] @ np.array([0.0, 0.0, 1.0])         # optical axis onto the support: sin(elevation)
    if kind == "room":
        drop = -room["floor_z_m"]
        assert 0.6 <= drop <= 0.8
        floor = np.abs(P[:, 2] + drop) < 0.01
        assert floor.mean() > 0.02 and on_support.mean() > 0.1            # the floor beyond the table's edge
        walls = [p for p in room["other_planes"] if "wall" in p["what"]]
        assert walls and (P[:, 2] > 0.05).mean() > 0.01                 # the wall behind, furniture
        assert room["table"]["under"] in ("legs", "slab") and 1 <= len(room["furniture"]) <= 3
        ids = set(np.unique(scene.instance_mask)) - {0}            # distractors beyond are not objects
        assert ids == {o.object_id for o in scene.gt.objects}
    elif kind == "tote":
        assert axis_down > np.cos(np.deg2rad(6.5))                       # straight down, within 6 deg
        assert room["floor_z_m"] < -0.02 and on_support.mean() > 0.05
        walls = (P[:, 2] > 0.02) & (P[:, 2] < room["tote"]["wall_height_m"] + 0.01)
        assert walls.mean() > 0.01
    elif kind == "shelf":
        assert np.sin(np.deg2rad(5)) < axis_down < np.sin(np.deg2rad(21))    # nearly horizontal: 6-20 deg down
        assert {p["what"] for p in room["other_planes"]} >= {"shelf back", "board above", "side wall"}
        for o in scene.gt.objects:
            assert o.box_table.size[2] <= room["shelf"]["height_m"]
    elif kind == "textured":
        assert room["texture"] in ("checker", "tiles", "stripes", "marble", "speckle")
    else:
        assert set(room) == {"kind", "support", "support_plane", "other_planes", "depth_noise"}


def test_room_kinds_draw_from_their_own_stream(catalogue):
    """The kind ``table`` without the depth model is byte for byte the scene without ``room`` (the
    room's rng is a stream of its own); the same seed gives the same bytes; seeds differ."""
    plain = SynthConfig(**SMALL)
    a, _ = make_scene(catalogue, plain, 9, 1)
    b, _ = make_scene(catalogue, replace(plain, room=RoomConfig(kinds=(("table", 1.0),))), 9, 1)
    for x, y in ((a.rgb, b.rgb), (a.depth, b.depth), (a.instance_mask, b.instance_mask)):
        assert np.array_equal(x, y)
    assert "room" not in a.gt.extra and b.gt.extra["room"]["kind"] == "table"
    mixed = replace(plain, room=RoomConfig(kinds=tuple((k, 1.0) for k in KINDS), depth_noise=DepthNoise()))
    c, _ = make_scene(catalogue, mixed, 9, 3)
    d, _ = make_scene(catalogue, mixed, 9, 3)
    assert np.array_equal(c.rgb, d.rgb) and np.array_equal(c.depth, d.depth, equal_nan=True)
    assert json.dumps(c.gt.extra, sort_keys=True) == json.dumps(d.gt.extra, sort_keys=True)
    drawn = {make_scene(catalogue, mixed, 9, i)[0].gt.extra["room"]["kind"] for i in range(8)}
    assert len(drawn) >= 3


@pytest.fixture(scope="module")
def room_pair(catalogue):
    """A room scene twice: exact depth, and exact depth with one artefact at a time (callable)."""
    exact = dict(noise=NoiseModel(enabled=False))
    clean, _ = make_scene(catalogue, cfg_of("room", OFF, **exact), 3, 0)

    def with_(dn):
        s, _ = make_scene(catalogue, cfg_of("room", dn, **exact), 3, 0)
        assert np.array_equal(s.rgb, clean.rgb)                  # the same scene, only the depth differs
        return s
    return clean, with_


def _neigh(a, r, fn, fill):
    out = a.copy()
    H, W = a.shape
    p = np.pad(a, r, constant_values=fill)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out = fn(out, p[r + dy:r + dy + H, r + dx:r + dx + W])
    return out


def test_depth_holes_at_edges_on_the_far_side(room_pair):
    clean, with_ = room_pair
    s = with_(replace(OFF, edge_holes_px=2, edge_hole_prob=1.0))
    z = clean.depth
    new = (z > 0) & (s.depth == 0)
    near = _neigh(np.where(z > 0, z, 100.0), 2, np.minimum, 100.0)
    assert new.sum() > 50 and s.gt.extra["room"]["depth_noise"]["edge_holes"] == int(new.sum())
    assert np.all(z[new] - near[new] > 0.02)                    # each hole beside something 2 cm nearer
    near1 = _neigh(np.where(z > 0, z, 100.0), 1, np.minimum, 100.0)
    far1 = (z > 0) & (z - near1 > 0.02)                        # right beside an edge, on its far side
    assert far1.sum() > 20 and new[far1].all()                 # with edge_hole_prob 1, every one a hole


def test_flying_pixels_between_the_two_sides_of_an_edge(room_pair):
    clean, with_ = room_pair
    s = with_(replace(OFF, flying_prob=1.0))
    z, d = clean.depth, s.depth
    zz = np.where(z > 0, z, 100.0)
    lo, hi = _neigh(zz, 1, np.minimum, 100.0), _neigh(zz, 1, np.maximum, 100.0)
    off = (d > 0) & (np.abs(d - z) > 0.01)
    assert off.sum() > 50 and s.gt.extra["room"]["depth_noise"]["flying"] >= off.sum()
    assert np.all(hi[off] - lo[off] > 0.02)                      # only at edges
    inside = off & (hi < 99)
    assert np.all((d[inside] > lo[inside]) & (d[inside] < hi[inside]))   # strictly between the sides


def test_projector_shadows_beside_nearer_surfaces(room_pair):
    clean, with_ = room_pair
    s = with_(replace(OFF, shadow_baseline_m=0.08))
    z = clean.depth
    new = (z > 0) & (s.depth == 0)
    assert new.sum() > 20 and s.gt.extra["room"]["depth_noise"]["shadow"] == int(new.sum())
    # the projector is on the camera's +x side: a shadow lies on the -u side of what casts it
    zz = np.where(z > 0, z, 100.0)
    right = np.full_like(zz, 100.0)
    for k in range(1, 41):
        right[:, :-k] = np.minimum(right[:, :-k], zz[:, k:])
    assert (zz[new] - right[new] > 0.01).mean() > 0.95


def test_cropped_borders_and_sparse_depth(room_pair):
    clean, with_ = room_pair
    s = with_(replace(OFF, crop_px=(5, 5), crop_value="nan"))
    band = np.zeros(clean.depth.shape, bool)
    band[:5], band[-5:], band[:, :5], band[:, -5:] = True, True, True, True
    assert np.isnan(s.depth[band]).all() and not np.isnan(s.depth[~band]).any()
    assert np.array_equal(s.depth[~band], clean.depth[~band])
    z = with_(replace(OFF, crop_px=(3, 3)))
    assert (z.depth[:3] == 0).all() and (z.depth[3:-3, 3:-3] == clean.depth[3:-3, 3:-3]).all()
    sp = with_(replace(OFF, sparse_keep=0.1))
    frac = (sp.depth > 0).sum() / (clean.depth > 0).sum()
    assert 0.08 < frac < 0.12
    lines = with_(replace(OFF, sparse_keep=0.1, sparse_pattern="lines"))
    rows = np.flatnonzero((lines.depth > 0).any(1))
    assert len(rows) > 10 and set(np.diff(rows)) == {10}


def test_room_config_refuses_bad_fields():
    assert room_config_of({"kinds": {"tote": 1, "room": 2}}).kinds == (("room", 2.0), ("tote", 1.0))
    assert room_config_of({"kinds": {"room": 1}, "depth_noise": True}).depth_noise == DepthNoise()
    for bad, word in (({"kinds": {"attic": 1}}, "attic"), ({"kinds": {"room": 0}}, "weights"),
                      ({"kinds": {"room": 1}, "depth_noise": {"flying_prob": 2}}, "flying_prob"),
                      ({"kinds": {"room": 1}, "depth_noise": {"holes": 1}}, "holes"),
                      ({"kinds": {"room": 1}, "floor_drop_m": [0.9, 0.5]}, "floor_drop_m"),
                      ({"rooms": {}}, "rooms")):
        with pytest.raises(ConfigError, match=word):
            room_config_of(bad)
    with pytest.raises(ValueError, match="clutter"):
        SynthConfig(clutter=True, room=RoomConfig(kinds=(("tote", 1.0),)))


# --------------------------------------------------------------------------------- plane stage
def _plane(cap, *args):
    from goalgrasp_data.cli.plane import plane_cmd

    r = CliRunner().invoke(plane_cmd, [str(cap), "--json", *args])
    return r.exit_code, r.output


def _plane_verdicts(catalogue, tmp_path, kind, up: bool, seed: int, indices):
    """``gg-data plane`` on scenes of ``kind`` (written without their table_from_cam): per scene
    "right" (within 2 deg and 10 mm of the recorded support), "refused" (exit != 0 naming the flags
    that settle it) or "wrong (...)". ``up``: ``--up`` the true up direction (an IMU's)."""
    from goalgrasp_data.scene.capture_io import write_capture

    out = []
    for i in indices:
        scene, meshes = make_scene(catalogue, cfg_of(kind, DepthNoise()), seed, i)
        cap = tmp_path / f"{kind}_{seed}_{i}"
        write_capture(replace(scene, camera=scene.camera.with_table(None)), cap, meshes=meshes)
        sp = scene.gt.extra["room"]["support_plane"]
        args = ["--up", ",".join(f"{x:.9f}" for x in sp["normal_cam"])] if up else []
        code, text = _plane(cap, *args)
        if code != 0:
            assert "plane" in text and ("--pick" in text or "--up" in text or "--crop" in text), text
            out.append("refused")
            continue
        T = np.array(json.loads(text)["table_from_cam"])
        ang = np.rad2deg(np.arccos(np.clip(T[2, :3] @ sp["normal_cam"], -1, 1)))
        dh = abs(T[2, 3] - sp["offset_m"])
        out.append("right" if ang <= 2.0 and dh <= 0.010 else f"wrong ({ang:.1f} deg, {1000 * dh:.0f} mm)")
    return out


#: (id, kind, --up, seed, scene indices, how many must be right, why it is an expected failure or
#: None). The expected failures are the scenes on which ``gg-data plane`` (geometry/plane.py) is
#: silently wrong today; they are strict, so they fail the suite the day the plane gets them right
#: or refuses them (then the reason comes out). ``benchmarks/plane_rooms.py`` gives the counts over
#: more scenes. room-slab-floor are scenes where it once took the front face of the slab under the
#: table (13, 14) or the room's floor (19): now refused, never wrong.
PLANE_CASES = [
    ("table", "table", False, 0, (0, 1, 2), 2, None),
    ("textured", "textured", False, 0, (0, 1, 2), 2, None),
    ("room", "room", False, 0, (0, 1, 2), 2, None),
    ("room-slab-floor", "room", False, 1, (13, 14, 19), 0, None),
    ("room-up", "room", True, 0, (0, 1, 2, 3), 3, None),
    ("tote", "tote", False, 0, (0, 1, 2), 0, None),
    ("tote-up", "tote", True, 0, (0, 1, 2), 3, None),
    ("shelf", "shelf", False, 0, (0, 1, 2), 0, None),
    ("shelf-up", "shelf", True, 0, (0, 1, 2), 0, None),
]


@pytest.mark.parametrize("kind,up,seed,indices,min_right", [
    pytest.param(k, up, seed, ix, mr, id=name, marks=[pytest.mark.xfail(strict=True, reason=why)] if why else [])
    for name, k, up, seed, ix, mr, why in PLANE_CASES])
def test_plane_finds_the_support_or_refuses(catalogue, tmp_path, kind, up, seed, indices, min_right):
    verdicts = _plane_verdicts(catalogue, tmp_path, kind, up, seed, indices)
    assert all(v in ("right", "refused") for v in verdicts), verdicts
    assert verdicts.count("right") >= min_right, verdicts      # a support in view is found, not just refused


def test_cli_and_pipeline_carry_the_room(tmp_path):
    """``gg-data synth --room ... --depth-noise`` writes room scenes and refuses to resume a folder
    with other room settings; ``pipelines/rooms.yaml`` reads into the same RoomConfig form."""
    from goalgrasp_data.cli.synth import synth_cmd
    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.scene.capture_io import read_gt
    from goalgrasp_data.synth.source import synth_config_of

    out = tmp_path / "rooms"
    r = CliRunner().invoke(synth_cmd, ["--out", str(out), "--scenes", "1", "--room", "tote=1", "--depth-noise", "--quiet"])
    assert r.exit_code == 0, r.output
    gt = read_gt(out / "scene_000000" / "gt.json")
    assert gt.extra["room"]["kind"] == "tote" and gt.mix == "bin" and "depth_noise" in gt.extra["room"]
    man = json.loads((out / "synth.json").read_text())
    assert man["room"]["kinds"] == {"tote": 1.0} and man["room"]["depth_noise"]["shadow_baseline_m"] == 0.05
    r = CliRunner().invoke(synth_cmd, ["--out", str(out), "--scenes", "1", "--room", "tote=1", "--depth-noise", "--quiet"])
    assert r.exit_code == 0 and "nothing to do" in r.output, r.output          # the same settings resume
    r = CliRunner().invoke(synth_cmd, ["--out", str(out), "--scenes", "1", "--room", "shelf=1", "--quiet"])
    assert r.exit_code != 0 and "room" in r.output
    r = CliRunner().invoke(synth_cmd, ["--out", str(tmp_path / "x"), "--scenes", "1", "--room", "attic=1"])
    assert r.exit_code != 0 and "attic" in r.output and "shelf" in r.output
    cfg = synth_config_of(load_pipeline("pipelines/rooms.yaml").source)
    assert {k for k, _ in cfg.room.kinds} == set(KINDS) and cfg.room.depth_noise == DepthNoise()
    with pytest.raises(ConfigError, match="clutter"):
        synth_config_of({"kind": "synth", "scenes": 1, "clutter": True, "room": {"kinds": {"shelf": 1}}})
