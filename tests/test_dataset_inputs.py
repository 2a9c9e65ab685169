"""What a grasp network reads from a built dataset: compressed images read back bit-identical
(and shards without compression still read), on real HDF5 files of a real synthetic build."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from goalgrasp_data.dataset.pipeline import load_pipeline
from goalgrasp_data.dataset.reader import DatasetReader, validate_dataset
from goalgrasp_data.dataset.runner import build_dataset
from goalgrasp_data.dataset.store import CRC_ATTR, array_crc32

PIPE = {"schema_version": "1.0", "name": "test-inputs", "seed": 5,
        "source": {"kind": "synth", "scenes": 5, "mix": {"single": 2, "multi": 1, "occluded": 1},
                   "multi_objects": [2, 3]},
        "boxes": "rcv", "store": {"shard_mb": 3.0},
        "splits": {"fractions": {"train": 0.85, "val": 0.0, "test": 0.15}, "by": "template"}}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A serial build of a 5-scene pipeline with the default store settings (gzip images), split
    by object template."""
    base = tmp_path_factory.mktemp("inputs")
    (base / "cfg").mkdir()
    pipe = base / "cfg" / "pipe.yaml"
    pipe.write_text(yaml.safe_dump(PIPE))
    out = base / "ds"
    rep = build_dataset(load_pipeline(pipe), out, progress=False)
    assert len(rep.built) == 5 and not rep.failed
    return out


# -- compression -----------------------------------------------------------------------------------
def test_images_are_compressed_per_image_and_read_back_bit_identical(built):
    m = json.loads((built / "manifest.json").read_text())
    r = DatasetReader(built)
    for sid in r.scene_ids:
        g = r.group(sid)
        stored = raw = 0
        for name in ("rgb", "depth"):
            d = g[name]
            assert d.compression == "gzip" and d.shuffle and d.chunks == d.shape, (sid, name)
        for name in ("rgb", "depth", "instance_mask"):
            stored += g[name].id.get_storage_size()
            raw += g[name].nbytes
        assert stored <= 0.5 * raw, (sid, stored, raw)
        # the scene hash was computed from the arrays in memory before they were written: a read
        # that passes it returns every array bit for bit
        attrs, arrays = r.scene(sid, verify=True)
        assert attrs["sha256"] == m["scenes"][sid]["sha256"]
        for name in ("rgb", "depth"):
            assert int(g[name].attrs[CRC_ATTR]) == array_crc32(arrays[name])
    r.close()
    assert validate_dataset(built) == []


def test_shards_with_uncompressed_images_stay_readable(built, tmp_path):
    """A shard written before images were compressed (rgb and depth contiguous, unfiltered) reads
    and validates the same: the filter is a storage property, not part of the layout."""
    old = tmp_path / "old"
    shutil.copytree(built, old)
    ref = {sid: DatasetReader(built).scene(sid) for sid in DatasetReader(built).scene_ids}
    for shard in (old / "shards").glob("*.h5"):
        with h5py.File(shard, "r+") as f:
            for sid in f["scenes"]:
                g = f["scenes"][sid]
                for name in ("rgb", "depth"):
                    a, crc = g[name][()], g[name].attrs[CRC_ATTR]
                    del g[name]
                    g.create_dataset(name, data=a).attrs[CRC_ATTR] = crc
                    assert g[name].compression is None and g[name].chunks is None
    r = DatasetReader(old)
    for sid, (attrs, arrays) in ref.items():
        a2, x2 = r.scene(sid, verify=True)
        assert a2 == attrs and sorted(x2) == sorted(arrays)
        assert all(np.array_equal(x2[k], arrays[k], equal_nan=x2[k].dtype.kind == "f") and x2[k].dtype == arrays[k].dtype
                   for k in arrays)
    r.close()
    assert validate_dataset(old) == []


# -- the inputs networks take -------------------------------------------------------------------
def _inv(T):
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def test_object_items_serve_every_stored_grasp_field_in_the_frame_asked_for(built):
    from goalgrasp_data.dataset.loader import GRASP_FIELDS, ObjectDataset

    r = DatasetReader(built)
    frames = {f: ObjectDataset(built, accepted_only=False, sort=True, grasp_frame=f) for f in ("camera", "table", "object")}
    n_quality = 0
    for i in range(len(frames["camera"])):
        items = {f: d[i] for f, d in frames.items()}
        sid, j = items["camera"]["scene_id"], items["camera"]["object_index"]
        _, a = r.scene(sid)
        off = a["objects/grasp_offsets"]
        sl = slice(off[j], off[j + 1])
        order = np.argsort(-a["grasps/score"][sl], kind="stable")             # sort=True: best first
        stored = [k for k in a if k.startswith("grasps/")]
        assert {f"grasps/{f}" for f in GRASP_FIELDS} <= set(stored)
        for k in stored:                                                      # every stored field
            assert k in items["camera"], k
            if k != "grasps/pose":
                x = a[k][sl][order]
                assert np.array_equal(items["camera"][k].numpy(), x, equal_nan=x.dtype.kind == "f"), k
        n_quality += "grasps/quality/min_mu" in items["camera"]
        P = a["grasps/pose"][sl][order].astype(np.float64)
        T = a["camera/table_from_cam"]
        box = np.eye(4)
        box[:3, :3], box[:3, 3] = a["objects/box_R"][j], a["objects/box_center"][j]
        assert np.array_equal(items["camera"]["grasps/pose"].numpy(), a["grasps/pose"][sl][order])
        np.testing.assert_allclose(items["table"]["grasps/pose"].numpy(), T @ P, atol=1e-5)
        np.testing.assert_allclose(items["object"]["grasps/pose"].numpy(), _inv(box) @ T @ P, atol=1e-5)
    assert n_quality == len(frames["camera"])            # synthetic scenes: analytic quality stored
    r.close()
    with pytest.raises(Exception, match="grasp_frame: 'world'"):
        ObjectDataset(built, grasp_frame="world")


def test_object_grasps_are_shuffled_per_epoch_unless_sorted_and_points_resampled(built):
    from goalgrasp_data.dataset.loader import ObjectDataset

    d = ObjectDataset(built, points=256, seed=1)
    again = ObjectDataset(built, points=256, seed=1)
    big = [i for i in range(len(d)) if len(d[i]["grasps/score"]) > 3]
    assert big
    changed_order = changed_points = 0
    for i in big:
        e0 = d[i]
        assert np.array_equal(e0["grasps/pose"].numpy(), again[i]["grasps/pose"].numpy())     # seeded
        assert np.array_equal(e0["points"].numpy(), again[i]["points"].numpy())
        d.set_epoch(1)
        e1 = d[i]
        d.set_epoch(0)
        s0, s1 = e0["grasps/score"].numpy(), e1["grasps/score"].numpy()
        assert sorted(s0.tolist()) == sorted(s1.tolist())                  # the same grasps, another order
        changed_order += not np.array_equal(s0, s1)
        changed_points += not np.array_equal(e0["points"].numpy(), e1["points"].numpy())
    assert changed_order == len(big) and changed_points >= len(big) - 1
    srt = ObjectDataset(built, sort=True)[big[0]]["grasps/score"].numpy()
    assert np.all(np.diff(srt) <= 0)
    # table removal: no object point within the margin above the table (table frame z)
    low = ObjectDataset(built, points=256, table_margin_m=0.003)
    for i in range(len(low)):
        p = low[i]["points"].numpy()
        assert not p.any() or p[:, 2].min() >= 0.003
    # points in the object's box frame lie within the box (+ the 5 mm margin)
    box = ObjectDataset(built, points=128, points_frame="object")
    for i in range(len(box)):
        it = box[i]
        p = it["points"].numpy()
        assert np.all(np.abs(p) <= it["box_size"].numpy() / 2 + 0.0051)


def test_scene_points_in_a_stated_frame_with_table_removal_and_a_seed_per_epoch(built):
    from goalgrasp_data.dataset.loader import SceneDataset

    tab = SceneDataset(built, points=2048, seed=4)
    cam = SceneDataset(built, points=2048, seed=4, points_frame="camera")
    cut = SceneDataset(built, points=2048, seed=4, table_margin_m=0.005)
    for i in range(len(tab)):
        a, b = tab[i], cam[i]
        T = a["camera/table_from_cam"].numpy()
        pc, pt = b["points"].numpy().astype(np.float64), a["points"].numpy()
        assert pt.shape == (2048, 3)
        np.testing.assert_allclose(pc @ T[:3, :3].T + T[:3, 3], pt, atol=1e-5)   # same sample, two frames
        z = cut[i]["points"].numpy()[:, 2]
        assert z.min() >= 0.005 and (pt[:, 2] < 0.005).any()                    # the table is there without it
        tab.set_epoch(1)
        assert not np.array_equal(tab[i]["points"].numpy(), pt)
        tab.set_epoch(0)


def test_dataloader_workers_serve_the_epoch_set_before_it(built):
    import torch

    from goalgrasp_data.dataset.loader import ObjectDataset, collate_ragged

    d = ObjectDataset(built, points=64, seed=2)
    d.set_epoch(3)
    want = {(d[i]["scene_id"], d[i]["object_index"]): d[i]["points"].numpy() for i in range(len(d))}
    dl = torch.utils.data.DataLoader(d, batch_size=2, num_workers=2, collate_fn=collate_ragged)
    seen = 0
    for b in dl:
        for k in range(len(b["scene_id"])):
            assert np.array_equal(b["points"][k].numpy(), want[(b["scene_id"][k], b["object_index"][k])])
            seen += 1
    assert seen == len(d)


# -- graded labels ---------------------------------------------------------------------------------
def test_graded_labels_are_stored_with_contacts_and_success_derived_from_them(built, tmp_path):
    from goalgrasp_data.dataset.record import GRADED_GRID, SCHEMA_VERSION

    assert SCHEMA_VERSION == "1.4.0"
    r = DatasetReader(built)
    stroke = json.loads(r.root_attrs["gripper"])["stroke_m"][1]
    graded = contacts = 0
    for sid in r.scene_ids:
        _, a = r.scene(sid)
        mu, ok = a["grasps/quality/min_mu"], a["grasps/quality/success"]
        assert np.all(np.isin(mu, np.array(GRADED_GRID, np.float32)) | np.isposinf(mu))
        want = (mu <= np.float32(0.4)) & ~a["grasps/quality/collision"] & a["grasps/quality/contact_both"] \
            & (a["grasps/width"] <= stroke + 1e-6)
        assert np.array_equal(ok, want)
        graded += int(np.isin(mu, np.float32([0.1, 0.3, 0.5, 0.7, 0.9])).sum())    # off the old grid
        both = a["grasps/quality/contact_both"]
        for k in ("contact_left", "contact_right", "normal_left", "normal_right"):
            x = a[f"grasps/quality/{k}"]
            assert x.shape == (len(mu), 3) and x.dtype == np.float32
            assert np.isfinite(x[both]).all()
        n = a["grasps/quality/normal_left"][both]
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
        contacts += int(both.sum())
    assert graded > 0 and contacts > 0
    r.close()
    # validate names a success label that does not follow from min_mu
    bad = tmp_path / "bad"
    shutil.copytree(built, bad)
    sid = DatasetReader(bad).scene_ids[0]
    with h5py.File(DatasetReader(bad).shard_of(sid), "r+") as f:
        g = f["scenes"][sid]
        mu = g["grasps/quality/min_mu"][()]
        mu[0] = 0.35                                                # off the grid
        g["grasps/quality/min_mu"][...] = mu
    problems = validate_dataset(bad)
    assert any("off the graded grid" in p for p in problems), problems


# -- honest splits and the example -----------------------------------------------------------------
def test_template_split_holds_every_test_template_out_of_train(built):
    from goalgrasp_data.dataset.build import held_out_split, key_split

    r = DatasetReader(built)
    m = json.loads((built / "manifest.json").read_text())
    assert m["identity"]["config"]["splits"]["by"] == "template"       # the manifest says which split
    seen = {"train": set(), "val": set(), "test": set()}
    for sid in r.scene_ids:
        attrs, a = r.scene(sid)
        tpl = a["gt_objects/template"]
        assert tpl.dtype == np.int16 and len(tpl) == len(a["gt_objects/object_id"])
        assert np.all((tpl >= 0) & (tpl < 8))                         # every object's template found
        keys = [f"{c.decode()}#{int(v)}" for c, v in zip(a["gt_objects/category"], tpl, strict=True)]
        assert attrs["split"] == held_out_split(5, sorted(set(keys)), PIPE["splits"]["fractions"])
        assert attrs["split"] == m["scenes"][sid]["split"]
        seen[attrs["split"]] |= set(keys)
    r.close()
    # a train scene holds train templates only (a test scene may hold train ones beside its test one)
    assert all(key_split(5, k, PIPE["splits"]["fractions"]) == "train" for k in seen["train"])
    test_only = {k for k in seen["test"] if key_split(5, k, PIPE["splits"]["fractions"]) == "test"}
    assert test_only and not test_only & seen["train"]                  # no test object in train
    assert seen["train"]


def test_the_example_trains_off_the_test_split_saves_and_evaluates(built, tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_grasp_scorer",
                                                  Path(__file__).resolve().parents[1] / "docs/examples/train_grasp_scorer.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(ValueError, match="test split is for evaluate only"):
        mod.train(str(built), epochs=1, split=("train", "test"), workers=0)
    out = tmp_path / "scorer.pt"
    losses = mod.train(str(built), epochs=4, split="train", workers=0, out=str(out))
    assert out.is_file() and losses[-1] < losses[0]
    state = __import__("torch").load(out, weights_only=True)          # tensors only
    assert state["mean"].shape == (17,) and (state["std"] > 0).all()
    res = mod.evaluate(str(built), str(out), split="test", bootstrap=200)
    assert res["objects"] > 0 and 0.0 <= res["auc"] <= 1.0
    for name in ("model", "pipeline", "random"):
        v, (lo, hi) = res[f"top5_{name}"], res[f"top5_{name}_ci"]
        assert 0.0 <= lo <= v <= hi <= 1.0
    lo, hi = res["top5_model_minus_pipeline_ci"]
    assert lo <= res["top5_model_minus_pipeline"] <= hi
    # AUC helper against the pairwise definition
    s, y = np.array([0.1, 0.4, 0.4, 0.9, 0.2]), np.array([0, 1, 0, 1, 0], bool)
    pairs = [(a > b) + 0.5 * (a == b) for a in s[y] for b in s[~y]]
    assert mod.auc(s, y) == pytest.approx(np.mean(pairs))


def test_scene_affine_batches_cover_every_object_once_and_keep_scenes_to_one_worker(built):
    import torch

    from goalgrasp_data.dataset.loader import ObjectDataset, SceneAffineBatches, collate_ragged

    d = ObjectDataset(built, points=32, grasp_fields=("pose", "quality/success"))
    assert {k for k in d[0] if k.startswith("grasps/")} == {"grasps/pose", "grasps/quality/success"}
    sampler = SceneAffineBatches(d, batch_size=2, num_workers=2, seed=1)
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        batches = list(sampler)
        assert len(batches) == len(sampler)
        flat = [i for b in batches for i in b]
        assert sorted(flat) == list(range(len(d)))                     # each object once an epoch
        for b in batches:                     # a batch holds the scenes of one worker (scene index % 2)
            assert len({int(d._scene_of[i]) % 2 for i in b}) == 1
    dl = torch.utils.data.DataLoader(d, batch_sampler=sampler, num_workers=2, collate_fn=collate_ragged)
    got = {}
    for b in dl:
        for k in range(len(b["scene_id"])):
            got[(b["scene_id"][k], b["object_index"][k])] = b["grasps/pose"][k].numpy()
    assert len(got) == len(d)
    for i in range(len(d)):
        it = d[i]
        assert np.array_equal(got[(it["scene_id"], it["object_index"])], it["grasps/pose"].numpy())
    with pytest.raises(Exception, match="grasp_fields: \\['nope'\\]"):
        ObjectDataset(built, grasp_fields=("nope",))


# -- hard negatives ----------------------------------------------------------------------------------
def test_perturbations_stay_within_their_bounds_and_keep_the_grasp_convention():
    from goalgrasp_data.grasp.graspset import GraspSet, frames_from_xy
    from goalgrasp_data.grasp.perturb import PerturbConfig, perturb

    rng = np.random.default_rng(0)
    n = 50
    R = frames_from_xy(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)))
    g = GraspSet(R, rng.normal(size=(n, 3)) * 0.1, rng.uniform(0.02, 0.08, n), np.full(n, 0.02),
                 np.zeros(n, np.int16), "cam")
    cfg = PerturbConfig(per_grasp=3, shift_m=0.01, tilt_rad=np.deg2rad(15), width_m=0.01)
    p = perturb(g, np.random.default_rng(1), cfg)
    src = p.extra["perturbed_from"]
    assert len(p) == 3 * n and np.array_equal(src, np.repeat(np.arange(n), 3))
    np.testing.assert_allclose(np.einsum("nji,njk->nik", p.R, p.R), np.broadcast_to(np.eye(3), (3 * n, 3, 3)),
                               atol=1e-9)
    assert np.allclose(np.linalg.det(p.R), 1.0)
    d = p.T - g.T[src]
    assert np.abs(np.einsum("ni,ni->n", d, g.R[src][:, :, 0])).max() < 1e-9       # no shift along X
    assert np.abs(d).max() <= 0.01 * np.sqrt(2) + 1e-9
    cos = np.einsum("ni,ni->n", p.R[:, :, 0], g.R[src][:, :, 0])
    assert np.all(cos >= np.cos(np.deg2rad(15) * np.sqrt(2)) - 1e-9) and (cos < 1 - 1e-6).any()
    assert np.abs(p.width - g.width[src]).max() <= 0.01 + 1e-12
    with pytest.raises(ValueError, match="per_grasp"):
        PerturbConfig(per_grasp=-1)


def test_a_build_with_hard_negatives_labels_copies_on_both_sides_of_the_boundaries(tmp_path):
    pipe = dict(PIPE, name="test-hard", seed=8, hard_negatives={"per_grasp": 2},
                source=dict(PIPE["source"], scenes=2, mix={"single": 1, "multi": 1}))
    (tmp_path / "cfg").mkdir()
    path = tmp_path / "cfg" / "pipe.yaml"
    path.write_text(yaml.safe_dump(pipe))
    out = tmp_path / "ds"
    rep = build_dataset(load_pipeline(path), out, progress=False)
    assert len(rep.built) == 2
    assert validate_dataset(out) == []
    r = DatasetReader(out)
    copies = acc_copies = ok_copies = 0
    for sid in r.scene_ids:
        _, a = r.scene(sid)
        pf, fb, off = a["grasps/perturbed_from"], a["grasps/filter_bits"], a["objects/grasp_offsets"]
        for j in range(len(off) - 1):
            rows = np.arange(off[j], off[j + 1])
            own, cp = rows[pf[rows] < 0], rows[pf[rows] >= 0]
            assert np.all(np.isin(pf[cp], own))                     # copies of this object's grasps
            assert np.all(fb[pf[cp]] == 0)                          # ... of accepted ones
            assert len(cp) == 2 * int((fb[own] == 0).sum())
            assert own.max(initial=-1) < cp.min(initial=len(pf))   # after the object's own grasps
        cp = pf >= 0
        copies += int(cp.sum())
        acc_copies += int((fb[cp] == 0).sum())
        ok_copies += int(a["grasps/quality/success"][cp].sum())
    r.close()
    assert copies > 0 and 0 < acc_copies < copies and 0 < ok_copies < copies   # both sides of each boundary
