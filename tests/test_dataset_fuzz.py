"""Bit flips in a built shard (fixed seeds): every reader either serves a scene exactly as it was
built or names the damaged scene (or shard) in a ``DatasetError``; no other exception, and the
scenes of the intact shard are always served. Readers: ``DatasetReader.scene``, ``SceneDataset``,
``ObjectDataset``, ``validate_dataset``, ``dataset_info``, ``export_graspnet``."""

from __future__ import annotations

import json
import random
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from test_dataset import write_pipeline

from goalgrasp_data.dataset.export import export_graspnet
from goalgrasp_data.dataset.loader import ObjectDataset, SceneDataset
from goalgrasp_data.dataset.pipeline import load_pipeline
from goalgrasp_data.dataset.reader import DatasetReader, dataset_info, validate_dataset
from goalgrasp_data.dataset.runner import build_dataset
from goalgrasp_data.dataset.store import DatasetError

TRIALS = 30
SCENES = ("scene_000000", "scene_000001", "scene_000002")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """3 scenes without images (so flips land in metadata and grasps, not only pixels), ground-truth
    boxes; shard_mb 0.05 -> one scene per shard. Returns (folder, what every reader gives intact)."""
    base = tmp_path_factory.mktemp("fuzz")
    pipe = write_pipeline(base / "cfg", source={"kind": "synth", "scenes": 3, "mix": {"single": 1, "multi": 1},
                                                "multi_objects": [2, 3]},
                          boxes="gt", store={"shard_mb": 0.05, "images": False, "compression": "lzf"})
    ds = base / "ds"
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert sorted(rep.built) == list(SCENES)
    m = json.loads((ds / "manifest.json").read_text())
    assert [s["scenes"] for s in m["shards"]] == [[s] for s in SCENES]
    ref = read_all(ds, base / "ref_export")
    assert not ref["damage"] and validate_dataset(ds) == []
    return ds, ref


def as_np(x):
    return x.numpy() if isinstance(x, torch.Tensor) else x


def same(a: dict, b: dict) -> bool:
    if sorted(a) != sorted(b):
        return False
    for k in a:
        x, y = as_np(a[k]), as_np(b[k])
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (np.shape(x) == np.shape(y) and np.asarray(x).dtype == np.asarray(y).dtype
                    and np.array_equal(x, y)):
                return False
        elif x != y:
            return False
    return True


def read_all(ds: Path, out: Path) -> dict:
    """What each reader serves, per scene; ``damage`` lists (reader, scene or None, message) of
    every DatasetError. Any other exception fails the test."""
    got = {"scene": {}, "scene_ds": {}, "object_ds": {}, "export": {}, "damage": []}

    def named(reader, sid, e):
        got["damage"].append((reader, sid, str(e)))

    try:
        r = DatasetReader(ds)
    except DatasetError as e:
        named("reader", None, e)
        return got
    for sid in r.scene_ids:
        try:
            got["scene"][sid] = r.scene(sid)
        except DatasetError as e:
            named("scene", sid, e)
    r.close()
    sd = SceneDataset(ds)
    for i, sid in enumerate(sd.scene_ids):
        try:
            got["scene_ds"][sid] = sd[i]
        except DatasetError as e:
            named("scene_ds", sid, e)
    od = ObjectDataset(ds)
    for i in range(len(od)):
        sid = od.scene_ids[int(od._scene_of[i])]
        try:
            got["object_ds"][(sid, i)] = od[i]
        except DatasetError as e:
            named("object_ds", sid, e)
    try:
        got["validate"] = validate_dataset(ds)
    except DatasetError as e:
        named("validate", None, e)
    try:
        got["info"] = dataset_info(ds)
    except DatasetError as e:
        named("info", None, e)
    try:
        n = export_graspnet(ds, out, progress=False)
        for sid in n["damaged"]:
            named("export", sid, n["damaged"][sid])
        for sid in SCENES:
            f = out / sid / "kinect" / "0000.npy"
            if f.is_file():
                got["export"][sid] = {"rows": np.load(f), "camK": np.load(out / sid / "kinect" / "camK.npy")}
    except DatasetError as e:
        named("export", None, e)
    return got


#: the first bytes of a shard: superblock, root group, its attributes' heap and the first B-trees
METADATA_BYTES = 8192
#: signatures of HDF5 metadata blocks (B-tree nodes, local and global heaps, symbol table nodes)
SIGNATURES = re.compile(rb"TREE|HEAP|GCOL|SNOD")


def damage(path: Path, trial: int):
    """Trial ``trial``'s damage to shard file ``path`` (seeded), 1-4 changes of one of three kinds
    by ``trial % 3``: a flipped bit anywhere in the file; an inverted byte among its first
    ``METADATA_BYTES``; an inverted byte among the 32 from a metadata block's signature."""
    rng = random.Random(29_000 + trial)
    data = bytearray(path.read_bytes())
    blocks = [m.start() for m in SIGNATURES.finditer(data)]
    for _ in range(1 + trial % 4):
        kind = trial % 3
        if kind == 0:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        elif kind == 1:
            data[rng.randrange(min(len(data), METADATA_BYTES))] ^= 0xFF
        else:
            data[min(len(data) - 1, rng.choice(blocks) + rng.randrange(32))] ^= 0xFF
    path.write_bytes(bytes(data))


def check_trial(got: dict, ref: dict, damaged_sid: str, damaged_shard: str):
    """Each reader served the scene as built or named it; the other shards' scenes are served."""
    for reader in ("scene", "scene_ds", "export"):
        for sid, v in got[reader].items():
            assert same(v[1] if reader == "scene" else v, ref[reader][sid][1] if reader == "scene" else ref[reader][sid]), \
                f"{reader} served a changed {sid}"
    for key, v in got["object_ds"].items():
        assert same(v, ref["object_ds"][key]), f"ObjectDataset served a changed object {key}"
    for reader, sid, msg in got["damage"]:
        assert sid in (damaged_sid, None), (reader, sid, msg)
        assert damaged_sid in msg or damaged_shard in msg, (reader, msg)
    served = {r: set(got[r]) if r != "object_ds" else {k[0] for k in got[r]}
              for r in ("scene", "scene_ds", "object_ds", "export")}
    named_sids = {sid for _, sid, _ in got["damage"]}
    whole = [d for d in got["damage"] if d[1] is None]
    assert not whole, f"a reader gave up on the whole dataset for damage in one shard: {whole}"
    for sid in SCENES:
        if sid != damaged_sid:
            assert all(sid in s for s in served.values()), f"intact {sid} was not served: {served}"
    if damaged_sid not in served["scene"]:
        assert damaged_sid in named_sids
    changed = any(damaged_sid not in served[r] for r in served)
    if changed:
        assert got["validate"], "a reader refused the damaged scene but validate found nothing"
    assert set(got["info"]["unreadable"]) <= {damaged_sid}, got["info"]["unreadable"]
    assert all(damaged_sid in p or damaged_shard in p for p in got["validate"]), got["validate"]


@pytest.mark.parametrize("block", range(3))
def test_bit_flips_in_a_shard_are_named_or_harmless(built, tmp_path, block):
    """TRIALS seeded trials in 3 blocks: 1-4 flipped bits anywhere in one shard (the middle one's in
    blocks 0 and 1; in block 2 the first one's, whose root attributes the readers use first)."""
    ds0, ref = built
    k = 0 if block == 2 else 1
    sid, shard = SCENES[k], f"shard-0000{k}.h5"
    outcomes = {"intact": 0, "named": 0}
    for t in range(block * TRIALS // 3, (block + 1) * TRIALS // 3):
        ds = tmp_path / f"t{t}"
        shutil.copytree(ds0, ds)
        damage(ds / "shards" / shard, t)
        got = read_all(ds, tmp_path / f"gn{t}")
        check_trial(got, ref, sid, shard)
        outcomes["named" if got["damage"] else "intact"] += 1
        shutil.rmtree(ds)
    print(f"block {block}: {outcomes}")
    assert sum(outcomes.values()) == TRIALS // 3


def test_a_flipped_bit_that_renames_a_required_dataset_is_never_served(built, tmp_path):
    """Issue 29 finding 6: one flipped bit renamed camera/table_from_cam and SceneDataset served
    the scene without it, no error."""
    ds0, ref = built
    ds = tmp_path / "ds"
    shutil.copytree(ds0, ds)
    shard = ds / "shards" / "shard-00001.h5"
    data = bytearray(shard.read_bytes())
    i = data.find(b"table_from_cam")
    assert i > 0 and data.find(b"table_from_cam", i + 1) < 0
    data[i + 13] ^= 1                                   # 'm' -> 'l': camera/table_from_cal
    shard.write_bytes(bytes(data))
    sd = SceneDataset(ds)
    with pytest.raises(DatasetError, match=r"shard-00001.h5: scene scene_000001: damaged \(camera/table_from_cam: missing"):
        sd[1]
    assert same(sd[0], ref["scene_ds"]["scene_000000"]) and same(sd[2], ref["scene_ds"]["scene_000002"])
    with pytest.raises(DatasetError, match="scene_000001"):
        SceneDataset(ds, fields=("camera/K", "instance_mask"))[1]     # asked for optional fields only
    assert SceneDataset(ds, fields=("camera/K",))[0]["camera/K"].shape == (3, 3)
    with pytest.raises(DatasetError, match="scene_000001"):
        DatasetReader(ds).scene("scene_000001", verify=False)
    problems = validate_dataset(ds)
    assert any("scene_000001/camera/table_from_cam: missing" in p for p in problems)
    got = read_all(ds, tmp_path / "gn")
    check_trial(got, ref, "scene_000001", "shard-00001.h5")
    assert sorted(got["export"]) == ["scene_000000", "scene_000002"]
