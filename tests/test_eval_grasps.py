"""Table I protocol on synthetic scenes, for our labels and for another detector's grasp files."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.errors import CaptureError
from goalgrasp_data.grasp.evaluate import TOP_K, aggregate, evaluate_scene, read_external_grasps
from goalgrasp_data.grasp.io import load_grasp_config, to_graspnet_rows
from goalgrasp_data.grasp.scene import scene_grasps
from goalgrasp_data.grasp.sources import objects_from_scene
from goalgrasp_data.scene.capture_io import read_capture
from goalgrasp_data.synth.runner import run_synth


@pytest.fixture(scope="module")
def scene_dirs(tmp_path_factory):
    out = tmp_path_factory.mktemp("evalscenes")
    run_synth(out, 3, seed=21, mix=(("multi", 1.0),), progress=False)
    return sorted(out.glob("scene_*"))


def test_our_labels_are_scored(scene_dirs, catalogue):
    gripper, cfg = load_grasp_config()
    recs, extra = evaluate_scene(scene_dirs[0], catalogue, gripper, cfg, "gt")
    scene = read_capture(scene_dirs[0])
    assert [r.object_id for r in recs] == [o.object_id for o in scene.gt.objects]
    for r in recs:
        assert 0 <= r.top5_m_beta <= 1 and 0 <= r.top5_success <= 1
        assert r.successful <= r.surviving <= r.candidates
        if r.top5_success > 0:
            assert r.top5_m_beta > 0
    assert any(r.successful > 0 for r in recs)
    summary = aggregate(recs, [extra])
    assert summary["multi"]["objects"] == len(recs) and summary["single"]["objects"] == 0
    assert summary["overall"]["top5_m_beta"] == pytest.approx(np.mean([r.top5_m_beta for r in recs]))


def test_external_graspnet_rows_score_like_ours(scene_dirs, catalogue, tmp_path):
    """Our own surviving grasps exported as GraspNet rows and scored as a foreign detector's get
    the same per-object results (same top 5, same analytic success)."""
    gripper, cfg = load_grasp_config()
    d = scene_dirs[1]
    scene = read_capture(d)
    objs, table_from_cam, _ = objects_from_scene(scene, "gt")
    from goalgrasp_data.grasp.observed import observation_from_scene

    res = scene_grasps(objs, table_from_cam, catalogue, gripper, cfg,
                       observation=observation_from_scene(scene, table_from_cam))
    g = res.grasps.select(np.flatnonzero(res.survivors))
    rows = to_graspnet_rows(g)
    air = rows[:3].copy()
    air[:, 13:16] = [[5.0, 5.0, 5.0]] * 3                       # far from every object: unassigned
    np.save(tmp_path / f"{d.name}.npy", np.concatenate([rows, air]).astype(np.float64))
    ours, _ = evaluate_scene(d, catalogue, gripper, cfg, "gt")
    theirs, extra = evaluate_scene(d, catalogue, gripper, cfg, "gt", tmp_path / f"{d.name}.npy")
    assert extra["unassigned"] == 3 and extra["external"] == len(rows) + 3
    assert not extra["missing_file"] and extra["origin_offset_m"] is None
    for a, b in zip(ours, theirs, strict=True):
        assert a.object_id == b.object_id
        assert b.surviving == a.surviving                     # every grasp went to its own object
        assert b.top5_success == pytest.approx(a.top5_success)
        assert b.top5_m_beta == pytest.approx(a.top5_m_beta, abs=1e-6)


def test_npz_conventions(tmp_path, scene_dirs, catalogue):
    gripper, cfg = load_grasp_config()
    scene = read_capture(scene_dirs[0])
    objs, tfc, _ = objects_from_scene(scene, "gt")
    g = scene_grasps(objs, tfc, catalogue, gripper, cfg).grasps.select(slice(0, 50))
    P = g.poses
    np.savez(tmp_path / "a.npz", poses=P, width=g.width, depth=g.depth)
    z = P.copy()                                                # z approach, x closing
    z[:, :3, :3] = np.stack([P[:, :3, 1], P[:, :3, 2], P[:, :3, 0]], axis=2)
    np.savez(tmp_path / "b.npz", poses=z, width=g.width, depth=g.depth, convention="z_approach")
    a, b = read_external_grasps(tmp_path / "a.npz"), read_external_grasps(tmp_path / "b.npz")
    np.testing.assert_allclose(a.R, g.R)
    np.testing.assert_allclose(b.R, g.R, atol=1e-12)
    np.savez(tmp_path / "c.npz", poses=P, width=g.width, convention="acronym")
    with pytest.raises(CaptureError, match="convention 'acronym' unknown"):
        read_external_grasps(tmp_path / "c.npz")
    np.save(tmp_path / "d.npy", np.zeros((4, 12)))
    with pytest.raises(CaptureError, match=r"\(n, 17\)"):
        read_external_grasps(tmp_path / "d.npy")
    np.savez(tmp_path / "e.npz", width=g.width)
    with pytest.raises(CaptureError, match="need 'poses'"):
        read_external_grasps(tmp_path / "e.npz")


@pytest.mark.parametrize("boxes", ["visible", "visible-fit"])
def test_cli_eval_grasps(scene_dirs, tmp_path, boxes):
    out = tmp_path / "eval.json"
    res = CliRunner().invoke(main, ["eval-grasps", str(scene_dirs[0].parent), "--boxes", boxes,
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "top-5 M x beta" in res.output and "multi" in res.output
    data = json.loads(out.read_text())
    assert data["summary"]["scenes"] == 3 and data["summary"]["boxes"] == boxes
    assert not data["summary"]["grasp_errors"]
    assert len(data["objects"]) >= 3 and TOP_K == 5


def test_a_scene_whose_grasps_fail_counts_zero_and_the_run_goes_on(scene_dirs, tmp_path, monkeypatch):
    """One scene's grasps raise (an error in our pipeline; a peer's unreadable grasp file) and
    another's ground truth is unreadable (a mesh gone): the run scores the rest, the first
    scene's objects count 0 in the average (a detector that fails on hard scenes must not gain),
    the second is listed as not scored, and the exit code says the run is partial (3)."""
    import shutil

    import goalgrasp_data.grasp.evaluate as ev

    root = tmp_path / "scenes"
    for d in scene_dirs:
        shutil.copytree(d, root / d.name)
    dirs = sorted(root.glob("scene_*"))
    bad_scene, gone_mesh = dirs[0].name, dirs[2]
    mesh = next(p for p in gone_mesh.rglob("*") if p.suffix in (".obj", ".ply", ".stl", ".glb"))
    mesh.unlink()
    real = ev.scene_grasps

    def crashes_on_one(objects, *a, **k):                           # a fault in our own pipeline
        if crashes_on_one.scene == bad_scene:
            raise IndexError("index 2 is out of bounds for axis 0 with size 2")
        return real(objects, *a, **k)

    real_objects = ev.objects_from_scene

    def objects(scene, *a, **k):
        crashes_on_one.scene = scene.name
        return real_objects(scene, *a, **k)

    monkeypatch.setattr(ev, "scene_grasps", crashes_on_one)
    monkeypatch.setattr(ev, "objects_from_scene", objects)
    out = tmp_path / "eval.json"
    res = CliRunner().invoke(main, ["eval-grasps", str(root), "--boxes", "gt", "--out", str(out), "-q"])
    assert res.exit_code == 3, res.output
    data = json.loads(out.read_text())
    s = data["summary"]
    assert list(s["failed"]) == [gone_mesh.name] and "mesh file is missing" in s["failed"][gone_mesh.name]
    assert list(s["grasp_errors"]) == [bad_scene] and s["grasp_errors"][bad_scene].startswith("IndexError")
    assert s["scenes"] == 2
    n_bad = len(read_capture(dirs[0]).gt.objects)
    bad = [r for r in data["objects"] if r["scene"] == bad_scene]
    good = [r for r in data["objects"] if r["scene"] == dirs[1].name]
    assert len(bad) == n_bad and all(r["top5_m_beta"] == 0 and r["candidates"] == 0 for r in bad)
    assert any(r["top5_m_beta"] > 0 for r in good)
    assert s["overall"]["objects"] == n_bad + len(good)
    assert s["overall"]["top5_m_beta"] == pytest.approx(np.mean([r["top5_m_beta"] for r in bad + good]))
    assert "its objects count 0" in res.output and "not scored" in res.output


def test_an_unreadable_peer_grasp_file_counts_zero(scene_dirs, catalogue, tmp_path):
    gripper, cfg = load_grasp_config()
    f = tmp_path / f"{scene_dirs[0].name}.npy"
    np.save(f, np.zeros((4, 12)))                                  # not GraspNet's (n, 17)
    recs, extra = evaluate_scene(scene_dirs[0], catalogue, gripper, cfg, "gt", f)
    assert "(n, 17)" in extra["grasp_error"] and not extra["missing_file"]
    assert recs and all(r.top5_m_beta == 0 and r.candidates == 0 for r in recs)
    assert aggregate(recs, [extra])["grasp_errors"] == {read_capture(scene_dirs[0]).name: extra["grasp_error"]}
