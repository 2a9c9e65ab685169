"""The physics replay's model, part by part, each measured in a real MuJoCo episode
(``goalgrasp_data.physics.sim``): grip force, closing speed, friction, mass, shape, settle."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.physics import convex
from goalgrasp_data.physics.sim import GraspSim, SimConfig


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("GG_DATA_CACHE", str(tmp_path / "cache"))


def _top_down(x, y, z, closing=(0, 1, 0)):
    """Hand frame at the fingertips (x, y, z), table frame: approach straight down, closing along ``closing``."""
    H = np.eye(4)
    H[:3, 0] = [0, 0, -1]
    H[:3, 1] = closing
    H[:3, 2] = np.cross(H[:3, 0], H[:3, 1])
    H[:3, 3] = [x, y, z]
    return H


def _block(size=(0.05, 0.05, 0.06)):
    m = trimesh.creation.box(extents=size)
    P = np.eye(4)
    P[2, 3] = size[2] / 2
    return (np.asarray(m.vertices), np.asarray(m.faces)), P


def _block_sim(cfg, kg=0.075, size=(0.05, 0.05, 0.06)):
    mesh, P = _block(size)
    rho = kg / np.prod(size)
    return GraspSim([mesh], [P], GripperSpec(), cfg, densities=[(rho, "test")])


def test_grip_delivers_the_stated_force_on_a_block():
    """The pads' normal forces on a rigid block (MuJoCo's contact forces, mj_contactForce: the load
    cell) settle at the stated 15 N each; the old position servo (kp 300 towards closed) gave half."""
    for F in (15.0, 25.0):
        res = _block_sim(SimConfig(grip_force_n=F)).run(_top_down(0, 0, 0.045), 0.05, 0, trace=True)
        tr = res["trace"]
        closed = (tr["phase"] == 1) & (tr["t"] > tr["t"][tr["phase"] == 1].max() - 0.15)
        f = tr["pad_force"][closed]
        assert res["held"]
        assert np.allclose(f, F, rtol=0.02), f"pad forces {f.min():.2f}-{f.max():.2f} N, stated {F} N"
    old = _block_sim(SimConfig.legacy()).run(_top_down(0, 0, 0.045), 0.05, 0)
    assert old["grip_force_n"] < 0.7 * 15.0


def test_fingers_close_at_the_stated_speed():
    """Closing on nothing, each finger moves at the stated speed (the damper), never faster; the
    old servo's 10 g fingers reached metres per second."""
    for v in (0.04, 0.02):
        res = _block_sim(SimConfig(close_speed_m_s=v)).run(_top_down(0, 0.2, 0.045), 0.05, 0, trace=True)
        tr = res["trace"]
        closing = tr["finger_v"][(tr["phase"] == 1) & (tr["t"] < tr["t"][tr["phase"] == 1].min() + 0.3)]
        assert np.abs(closing[3:] - v).max() < 0.03 * v, closing
        assert closing.max() <= 1.03 * v
    old = _block_sim(SimConfig.legacy()).run(_top_down(0, 0.2, 0.045), 0.05, 0, trace=True)
    assert old["trace"]["finger_v"].max() > 0.5


def test_grip_holds_what_friction_and_force_allow():
    """Pad friction (0.7, Menagerie's xArm pad) times the pad force bounds the weight held:
    2 mu F = 21 N, so a 1.8 kg block holds and a 2.6 kg block slips out."""
    cfg = SimConfig()
    assert cfg.pad_friction == 0.7
    cap_kg = 2 * cfg.pad_friction * cfg.grip_force_n / 9.81
    held = _block_sim(cfg, kg=0.85 * cap_kg).run(_top_down(0, 0, 0.045), 0.05, 0)
    heavy = _block_sim(cfg, kg=1.25 * cap_kg).run(_top_down(0, 0, 0.045), 0.05, 0)
    assert held["held"], held
    assert not heavy["held"] and heavy["outcome"] in ("grip_below_weight", "slipped"), heavy
    lo = _block_sim(cfg.with_(pad_friction=0.4), kg=0.85 * cap_kg).run(_top_down(0, 0, 0.045), 0.05, 0)
    assert not lo["held"]


def test_masses_come_from_the_catalogue(catalogue):
    """A mid-sized YCB category weighs its YCB mass; an object's mass is its true volume times its
    category's density (a bowl is not its hull full of material, as MuJoCo's default gave)."""
    from goalgrasp_data.synth.meshes import build_mesh

    for name, kg in (("large_box", 0.411), ("bowl", 0.147), ("mug", 0.118), ("banana", 0.066)):
        c = catalogue[name]
        rho, src = c.density_kg_m3()
        assert rho * abs(build_mesh(c.mesh, c.mid_params()).volume) == pytest.approx(kg, rel=1e-6)
        assert "YCB" in src
    bowl = build_mesh("bowl", catalogue["bowl"].mid_params())
    mesh = (np.asarray(bowl.vertices), np.asarray(bowl.faces))
    P = np.eye(4)
    P[2, 3] = -bowl.vertices[:, 2].min()
    new = GraspSim([mesh], [P], GripperSpec(), SimConfig(settle_s=0.0), densities=[catalogue["bowl"].density_kg_m3()])
    old = GraspSim([mesh], [P], GripperSpec(), SimConfig.legacy())
    assert new.masses[0] == pytest.approx(0.147, rel=1e-3)
    assert old.masses[0] > 3 * new.masses[0]


def test_catalogue_rejects_a_bad_mass(tmp_path):
    from goalgrasp_data.synth.catalogue import load_catalogue

    p = tmp_path / "c.yaml"
    p.write_text("categories:\n  thing:\n    shape_class: box\n    mesh: box\n"
                 "    size: {x: [0.05, 0.05], y: [0.05, 0.05], z: [0.05, 0.05]}\n    mass: {kg: -1}\n")
    with pytest.raises(ConfigError, match=r"categories.thing.mass"):
        load_catalogue(p)
    p.write_text(p.read_text().replace("{kg: -1}", "{density_kg_m3: 700, source: x}"))
    assert load_catalogue(p)["thing"].density_kg_m3() == (700.0, "x")


def _tape():
    ring = trimesh.creation.annulus(0.038, 0.0525, 0.048, sections=48)
    P = np.eye(4)
    P[2, 3] = 0.024
    return (np.asarray(ring.vertices), np.asarray(ring.faces)), P


def test_concave_objects_are_convex_parts_and_a_finger_fits_in_the_hole():
    """A grasp across a tape roll's wall puts one finger in the hole: it holds with CoACD's
    convex parts; on the one convex hull that fills the hole, the finger rests on the hull."""
    mesh, P = _tape()
    parts = convex.convex_parts(*mesh)
    assert len(parts) > 4
    centre = np.zeros(3)
    assert all(not trimesh.convex.convex_hull(p).contains([centre])[0] for p in parts)
    H = _top_down(0.04525, 0, 0.048 - 0.02, closing=(1, 0, 0))
    dens = [(900.0, "test")]
    new = GraspSim([mesh], [P], GripperSpec(), SimConfig(), densities=dens).run(H, 0.0145, 0)
    hull = GraspSim([mesh], [P], GripperSpec(), SimConfig(decompose=False), densities=dens).run(H, 0.0145, 0)
    assert new["held"], new
    assert not hull["held"] and hull["outcome"] in ("finger_on_hull", "pushed_on_approach", "missed"), hull


def test_decompositions_are_cached_per_mesh_up_to_scale():
    mesh, _ = _tape()
    stats = {}
    a = convex.convex_parts(*mesh, stats=stats)
    files = list(convex.cache_dir().glob("*.npz"))
    assert len(files) == 1 and stats == {"misses": 1}
    b = convex.convex_parts(mesh[0] * 1.3, mesh[1], stats=stats)          # the same mesh, scaled
    assert stats == {"misses": 1, "hits": 1}
    assert len(a) == len(b) and all(np.allclose(pa * 1.3, pb, atol=1e-6) for pa, pb in zip(a, b, strict=True))
    files[0].write_bytes(b"not an npz")                                   # damaged: recomputed
    c = convex.convex_parts(*mesh, stats=stats)
    assert stats["misses"] == 2 and len(c) == len(a)
    assert not list(convex.cache_dir().glob("*.tmp"))


def test_objects_settle_before_the_approach_and_untouched_ones_stay():
    """An object dropped from 5 mm comes to rest before the gripper arrives: the settle moved it,
    the episode starts from rest, and the object beside the target does not move."""
    mesh, P = _block()
    high = P.copy()
    high[2, 3] += 0.005
    beside = P.copy()
    beside[0, 3] = 0.12
    sim = GraspSim([mesh, mesh], [high, beside], GripperSpec(), SimConfig(), densities=[(500.0, ""), (500.0, "")])
    assert 0.004 < sim.settle_move_m[0] < 0.006 and sim.settle_move_m[1] < 1e-3
    res = sim.run(_top_down(0, 0, 0.045), 0.05, 0)
    assert res["held"] and res["untouched_move_m"] < 1e-3
    assert abs(res["rise_m"] - 0.10) < 0.01                 # measured from the settled height


def test_outcomes_name_the_failure():
    sim = _block_sim(SimConfig())
    assert sim.run(_top_down(0, 0.15, 0.045), 0.05, 0)["outcome"] == "missed"
    narrow = sim.run(_top_down(0, 0.0, 0.045), 0.02, 0)      # fingers open 36 mm onto a 5 cm block
    assert not narrow["held"] and narrow["outcome"] == "missed"     # fingertips on its top: no pinch


def _rec(scene, obj, grasp, score, ok, held, task="visible", analytic=None, outcome=None):
    sim = {"held": held, "outcome": outcome or ("held" if held else "slipped"), "target": obj, "task": task}
    if analytic is not None:
        sim["analytic_success"] = analytic
    return {"id": f"{scene}/{grasp}", "grasp": grasp, "object_index": obj, "score": score, "ok": ok,
            "mix": "occluded" if task == "occluded" else "multi", "sim": sim}


def test_paper_protocol_takes_the_best_executable_grasp_once():
    from goalgrasp_data.xarm.sim_eval import confusion, paper_protocol, sim_summary

    recs = [_rec("s0", 0, 1, 0.9, False, True), _rec("s0", 0, 2, 0.8, True, False), _rec("s0", 0, 3, 0.7, True, True),
            _rec("s0", 1, 4, 0.5, True, True), _rec("s0", 2, 5, 0.9, False, True),            # no executable grasp
            _rec("s1", 0, 1, 0.6, True, True, task="occluded"), _rec("s1", 1, 2, 0.9, True, False, task=None)]
    p = paper_protocol(recs)
    # target 0: the best executable grasp (score 0.8) dropped; target 1 held; target 2 has none
    assert {k: p["visible"][k] for k in ("tasks", "attempted", "held", "success_rate", "success_rate_attempted")} == \
        {"tasks": 3, "attempted": 2, "held": 1, "success_rate": 0.333, "success_rate_attempted": 0.5}
    assert p["visible"]["per_outcome"] == {"held": 1, "no_executable_grasp": 1, "slipped": 1}
    assert p["occluded"]["tasks"] == 1 and p["occluded"]["held"] == 1          # the non-target object is no task
    assert p["all"]["tasks"] == 4 and p["all"]["held"] == 2
    c = confusion([_rec("s", 0, i, 0.5, True, h, analytic=a) for i, (a, h) in
                   enumerate([(True, True), (True, True), (True, False), (False, True), (False, False)])])
    assert c["analytic_success"] == {"held": 2, "dropped": 1} and c["analytic_failure"] == {"held": 1, "dropped": 1}
    assert c["analytic_success_held_rate"] == 0.667
    s = sim_summary(recs, settle=[{"move_m": 0.0}, {"move_m": 0.02}])
    assert s["grasps"] == 7 and s["held"] == 5 and s["executable"] == 5 and s["settle"]["moved_over_10mm"] == 1


def test_a_searched_grasp_counts_for_the_paper_protocol_only():
    """Target 2's per-object grasp is not executable; the search found an executable one (held):
    the task is attempted and held, while the label view and the confusion matrix still hold
    only the per-object grasps."""
    from goalgrasp_data.xarm.sim_eval import confusion, label_view, paper_protocol

    found = _rec("s0", 2, 9, 0.4, True, True, analytic=True)
    found["search"] = True
    recs = [_rec("s0", 0, 1, 0.9, True, True, analytic=True), _rec("s0", 2, 5, 0.9, False, False, analytic=True), found]
    p = paper_protocol(recs)
    assert p["visible"]["tasks"] == 2 and p["visible"]["attempted"] == 2 and p["visible"]["held"] == 2
    assert label_view(recs)["grasps"] == 2 and label_view(recs)["held"] == 1
    assert confusion(recs)["analytic_success"] == {"held": 1, "dropped": 1}


def test_every_target_is_a_task_even_without_a_grasp():
    """Scene s0 has three targets: one with a held grasp, one detected but with no accepted grasp
    (no record), one no detection matched; the occluded scene s1's hidden target has no record
    either. All are tasks; the rates over all tasks, over those with an accepted grasp and over
    those tried differ accordingly."""
    import numpy as np

    from goalgrasp_data.xarm.sim_eval import paper_protocol, scene_tasks

    a0 = {"gt_objects/object_id": np.array([1, 2, 3]), "objects/gt_index": np.array([0, 1])}
    a1 = {"gt_objects/object_id": np.array([1, 2]), "gt_objects/is_target": np.array([False, True]),
          "objects/gt_index": np.array([0, 1])}
    tasks = scene_tasks("s0", {"mix": "multi"}, a0) + scene_tasks("s1", {"mix": "occluded"}, a1)
    assert [(t["task"], t["target"], t["detected"]) for t in tasks] == [
        ("visible", 0, True), ("visible", 1, True), ("visible", 2, False), ("occluded", 1, True)]
    p = paper_protocol([_rec("s0", 0, 1, 0.9, True, True)], tasks)
    v = p["visible"]
    assert (v["tasks"], v["with_accepted_grasp"], v["attempted"], v["held"]) == (3, 1, 1, 1)
    assert v["success_rate"] == 0.333 and v["success_rate_accepted"] == 1.0 and v["success_rate_attempted"] == 1.0
    assert v["per_outcome"] == {"held": 1, "no_accepted_grasp": 1, "not_detected": 1}
    assert p["occluded"]["tasks"] == 1 and p["occluded"]["held"] == 0
    assert p["all"]["tasks"] == 4 and p["all"]["success_rate"] == 0.25


def test_sim_verify_stage_stores_outcomes_and_resumes(tmp_path):
    """The optional pipeline stage replays the top-k accepted grasps per object and stores their
    outcome; validate and info know the array; an interrupted build resumes."""
    import json

    import yaml

    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.reader import DatasetReader, dataset_info, validate_dataset
    from goalgrasp_data.dataset.runner import build_dataset
    from goalgrasp_data.physics.sim import OUTCOMES

    raw = {"schema_version": "1.0", "name": "simv", "seed": 3,
           "source": {"kind": "synth", "scenes": 2, "mix": {"single": 1}},
           "boxes": "gt", "sim_verify": {"top_k": 2}, "store": {"images": False, "shard_mb": 50}}
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(raw))
    p = load_pipeline(tmp_path / "p.yaml")
    first = build_dataset(p, tmp_path / "ds", limit=1, progress=False)
    assert len(first.built) == 1
    rest = build_dataset(p, tmp_path / "ds", progress=False)
    assert rest.already == 1 and len(rest.built) == 1
    r = DatasetReader(tmp_path / "ds")
    assert json.loads(r.root_attrs["sim_outcomes"]) == list(OUTCOMES)
    replayed = 0
    for sid in r.scene_ids:
        _, a = r.scene(sid)
        so = a["grasps/sim/outcome"]
        fb, off = a["grasps/filter_bits"], a["objects/grasp_offsets"]
        assert so.dtype == np.int8 and len(so) == len(fb)
        assert np.all(so[fb != 0] == -1)                                   # only accepted grasps replayed
        for j in range(len(off) - 1):
            assert (so[off[j]:off[j + 1]] >= 0).sum() == min(2, int((fb[off[j]:off[j + 1]] == 0).sum()))
        replayed += int((so >= 0).sum())
    r.close()
    assert replayed > 0
    assert validate_dataset(tmp_path / "ds") == []
    info = dataset_info(tmp_path / "ds")
    assert info["grasps"]["sim_replayed"] == replayed and 0 <= info["grasps"]["sim_held"] <= 1
    bad = dict(raw, source={"kind": "captures", "path": "."})
    (tmp_path / "q.yaml").write_text(yaml.safe_dump(bad))
    with pytest.raises(ConfigError, match="sim_verify"):
        load_pipeline(tmp_path / "q.yaml")


def test_replay_regenerates_meshes_only_from_the_catalogue_the_dataset_was_built_from(tmp_path):
    """A dataset whose pipeline named its own catalogue: the physics replay refuses to regenerate
    its meshes from the shipped catalogue (the objects would not be the scene's), names the flag,
    refuses another file, and takes the catalogue it was built from."""
    import yaml

    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.dataset.runner import build_dataset
    from goalgrasp_data.physics.sim import SceneReplayer
    from goalgrasp_data.synth.catalogue import DEFAULT_CATALOGUE

    own = tmp_path / "my_catalogue.yaml"
    own.write_text("# our own copy\n" + Path(DEFAULT_CATALOGUE).read_text())
    raw = {"schema_version": "1.0", "name": "cat", "seed": 3,
           "source": {"kind": "synth", "scenes": 1, "mix": {"single": 1}, "catalogue": "my_catalogue.yaml"},
           "boxes": "gt", "store": {"images": False, "shard_mb": 50}}
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(raw))
    build_dataset(load_pipeline(tmp_path / "p.yaml"), tmp_path / "ds", progress=False)
    r = DatasetReader(tmp_path / "ds")
    try:
        with pytest.raises(ConfigError, match="my_catalogue.yaml.*--catalogue FILE"):
            SceneReplayer(r)
        with pytest.raises(ConfigError, match="sha256"):
            SceneReplayer(r, catalogue=DEFAULT_CATALOGUE)
        rep = SceneReplayer(r, catalogue=own)
        assert rep.catalogue.path == own and rep.catalogue.names()
    finally:
        r.close()
