"""build-dataset end to end: real synthetic scenes, the shipped RCV model, real HDF5 files,
real process kills, a real process pool and a real local Ray instance."""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from goalgrasp_data.dataset import runner as runner_mod
from goalgrasp_data.dataset.build import Item, scene_split
from goalgrasp_data.dataset.pipeline import load_pipeline, pipeline_from_dict
from goalgrasp_data.dataset.reader import DatasetReader, dataset_info, validate_dataset
from goalgrasp_data.dataset.record import SCHEMA_VERSION, SceneRecord, check_arrays
from goalgrasp_data.dataset.runner import build_dataset
from goalgrasp_data.dataset.store import SMALL_BYTES, DatasetError
from goalgrasp_data.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
GG = [str(Path(sys.executable).with_name("gg-data"))]

PIPE = {"schema_version": "1.0", "name": "test-tiny", "seed": 3,
        "source": {"kind": "synth", "scenes": 5, "mix": {"single": 1, "multi": 1, "occluded": 1},
                   "multi_objects": [2, 3]},
        "boxes": "rcv", "store": {"shard_mb": 3.0, "compression": "lzf"},
        "splits": {"fractions": {"train": 0.6, "val": 0.2, "test": 0.2}}}


def write_pipeline(folder: Path, **over) -> Path:
    d = json.loads(json.dumps(PIPE))
    d.update(over)
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "pipe.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def all_arrays(root: Path) -> dict:
    """{scene_id: (attrs, arrays)} of every built scene."""
    r = DatasetReader(root)
    out = {sid: r.scene(sid) for sid in r.scene_ids}
    r.close()
    return out


def assert_same_dataset(a: Path, b: Path):
    A, B = all_arrays(a), all_arrays(b)
    assert sorted(A) == sorted(B)
    for sid in A:
        (aa, xa), (ab, xb) = A[sid], B[sid]
        assert aa == ab, sid
        assert sorted(xa) == sorted(xb), sid
        for k in xa:
            assert xa[k].dtype == xb[k].dtype and np.array_equal(xa[k], xb[k]), f"{sid}/{k}"
    ma = json.loads((a / "manifest.json").read_text())
    mb = json.loads((b / "manifest.json").read_text())
    # same shard layout and scene records too. HDF5 can lay out identical content in a file a byte
    # or two longer or shorter (1-2 bytes of 2.7-5.4 MB in about one run of five of the crash
    # test), so file sizes ("bytes") are compared to within 0.1 % and everything else exactly
    assert_same_records(ma["shards"], mb["shards"])
    assert sorted(ma["scenes"]) == sorted(mb["scenes"])
    assert_same_records([ma["scenes"][k] for k in sorted(ma["scenes"])], [mb["scenes"][k] for k in sorted(mb["scenes"])])


def assert_same_records(ra: list[dict], rb: list[dict]):
    def strip(r):
        return {k: v for k, v in r.items() if k != "bytes"}

    assert [strip(r) for r in ra] == [strip(r) for r in rb]
    for a, b in zip(ra, rb, strict=True):
        assert ("bytes" in a) == ("bytes" in b)
        if "bytes" in a:
            assert abs(a["bytes"] - b["bytes"]) <= 1e-3 * a["bytes"], (a, b)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The reference: an uninterrupted serial build of the tiny pipeline."""
    base = tmp_path_factory.mktemp("tiny")
    pipe = write_pipeline(base / "cfg")
    out = base / "ref"
    rep = build_dataset(load_pipeline(pipe), out, progress=False)
    assert len(rep.built) + len(rep.failed) == 5
    return pipe, out, rep


# -- pipelines -----------------------------------------------------------------------------------
def test_shipped_pipelines_validate():
    for name in ("smoke", "tabletop-1000"):
        p = load_pipeline(name)
        assert p.name == name
    p = load_pipeline("tabletop-1000")
    assert p.source["scenes"] == 1000 and p.source["multi_objects"] == [2, 8]   # paper Sec. IV / VI-C


@pytest.mark.parametrize("patch, field", [
    ({"sede": 1}, "sede"),                                           # unknown key
    ({"seed": "zero"}, "seed"),                                      # wrong type
    ({"store": {"shard_mb": -1}}, "store/shard_mb"),
    ({"boxes": "magic"}, "boxes"),
    ({"source": {"kind": "synth", "scenes": 3, "colour": 1}}, "source"),
])
def test_bad_pipeline_names_the_field(tmp_path, patch, field):
    d = dict(PIPE, **patch)
    with pytest.raises(ConfigError) as e:
        pipeline_from_dict(d, tmp_path, where="p.yaml")
    assert field in str(e.value) and "p.yaml" in str(e.value)


def test_pipeline_paths_are_checked(tmp_path):
    with pytest.raises(ConfigError, match="grasp_config"):
        pipeline_from_dict(dict(PIPE, grasp_config="nope.yaml"), tmp_path)
    with pytest.raises(ConfigError, match="source.path"):
        pipeline_from_dict(dict(PIPE, source={"kind": "captures", "path": "missing"}), tmp_path)
    with pytest.raises(ConfigError, match="not valid YAML"):
        (tmp_path / "bad.yaml").write_text("a: [1, 2\n")
        load_pipeline(tmp_path / "bad.yaml")


def test_scene_split_is_stable_and_follows_fractions():
    fr = {"train": 0.8, "val": 0.1, "test": 0.1}
    s = [scene_split(0, f"scene_{i:06d}", fr) for i in range(4000)]
    assert s == [scene_split(0, f"scene_{i:06d}", fr) for i in range(4000)]
    share = {k: s.count(k) / len(s) for k in fr}
    assert abs(share["train"] - 0.8) < 0.03 and abs(share["val"] - 0.1) < 0.02
    assert scene_split(0, "x", {"train": 0, "val": 0, "test": 1}) == "test"


# -- the build -----------------------------------------------------------------------------------
def test_build_writes_layout_and_validates(tiny):
    pipe, out, rep = tiny
    assert validate_dataset(out) == []
    m = json.loads((out / "manifest.json").read_text())
    assert len(m["shards"]) >= 2                   # shard_mb 3: size-capped shards
    assert all(s["closed"] for s in m["shards"][:-1])
    assert not list((out / "staging").glob("*.h5"))
    r = DatasetReader(out)
    root = r.root_attrs
    assert root["schema_version"] == SCHEMA_VERSION == "1.4.0" and root["generator"].startswith("goalgrasp-data ")
    assert json.loads(root["pipeline"])["name"] == "test-tiny" and root["seed"] == 3
    assert json.loads(root["gripper"])["stroke_m"] == [0.0, 0.084]
    assert str(REPO) not in json.dumps({k: str(v) for k, v in root.items()})      # no absolute paths
    n_rejected = n_quality = 0
    for sid in r.scene_ids:
        attrs, a = r.scene(sid)
        assert attrs["box_source"] == "rcv" and attrs["split"] in ("train", "val", "test")
        assert a["rgb"].shape == (576, 640, 3) and a["depth"].dtype == np.float32
        assert len(a["gt_objects/object_id"]) >= 1                    # gt beside the RCV boxes
        assert a["objects/grasp_offsets"][-1] == len(a["grasps/pose"])
        n_rejected += int((a["grasps/filter_bits"] != 0).sum())
        n_quality += int(a["grasps/quality/success"].sum()) if "grasps/quality/success" in a else 0
        with h5py.File(r.shard_of(sid), "r") as f:
            d = f["scenes"][sid]["grasps/pose"]
            if d.nbytes > SMALL_BYTES:                  # large datasets chunked and compressed
                assert d.compression == "lzf" and d.chunks is not None
            else:                                       # small ones contiguous (store.SMALL_BYTES)
                assert d.compression is None and d.chunks is None
    assert n_rejected > 0                               # rejected candidates are kept, flagged
    assert n_quality > 0                                # analytic quality on synthetic scenes
    r.close()


def test_info_counts(tiny):
    _, out, rep = tiny
    assert DatasetReader(out) is not DatasetReader(out)     # every reader reads the manifest as it is now
    info = dataset_info(out)
    assert info["scenes"]["done"] == len(rep.built) and info["scenes"]["failed"] == len(rep.failed)
    assert sum(info["splits"].values()) == len(rep.built)
    assert info["objects"] == sum(info["objects_per_category"].values())
    assert info["grasps"]["candidates"] >= info["grasps"]["accepted"] > 0
    cli = subprocess.run(GG + ["info", str(out)], capture_output=True, text=True, cwd=REPO)
    assert cli.returncode == 0 and "grasps" in cli.stdout and "splits" in cli.stdout
    ok = subprocess.run(GG + ["validate", str(out), "--json"], capture_output=True, text=True, cwd=REPO)
    assert ok.returncode == 0 and json.loads(ok.stdout) == {"dataset": str(out), "valid": True, "problems": [],
                                                            "incomplete": None}


def test_resume_of_a_complete_build_does_nothing(tiny, tmp_path):
    pipe, out, _ = tiny
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    rep = build_dataset(load_pipeline(pipe), copy, progress=False)
    assert rep.built == [] and rep.already == 5
    assert_same_dataset(out, copy)


def test_other_settings_refuse_to_resume(tiny, tmp_path):
    pipe, out, _ = tiny
    other = write_pipeline(tmp_path / "cfg", seed=4)
    with pytest.raises(ConfigError, match="seed"):
        build_dataset(load_pipeline(other), out, progress=False)


def test_kill_9_part_way_then_resume_equals_uninterrupted(tiny, tmp_path):
    pipe, ref, _ = tiny
    out = tmp_path / "killed"
    proc = subprocess.Popen(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(out), "--quiet"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    man = out / "manifest.json"
    deadline = time.time() + 240
    resolved = 0
    while time.time() < deadline and proc.poll() is None:
        if man.exists():
            try:
                resolved = len(json.loads(man.read_text())["scenes"])
            except (json.JSONDecodeError, KeyError):
                pass
            if resolved >= 3:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "the build finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert 3 <= resolved < 5
    partial = json.loads(man.read_text())
    assert any(e["status"] in ("staged", "done") for e in partial["scenes"].values())
    rep = build_dataset(load_pipeline(pipe), out, progress=False)
    assert rep.already >= 3 and len(rep.built) + len(rep.failed) <= 2
    assert validate_dataset(out) == []
    assert_same_dataset(ref, out)


class Crash(BaseException):
    """Stands for the process dying at a rename."""


def test_crash_at_every_rename_then_resume_equals_uninterrupted(tiny, tmp_path, monkeypatch):
    """The process dies at each os.replace of a build in turn (the moments files change);
    each time a rerun ends with the reference arrays and shard layout."""
    pipe, ref, _ = tiny
    recs = {}
    for sid, (attrs, arrays) in all_arrays(ref).items():
        attrs = {k: v for k, v in attrs.items() if k != "sha256"}
        recs[sid] = SceneRecord(sid, int(attrs["index"]), attrs, arrays)
    failed = {sid: e for sid, e in json.loads((ref / "manifest.json").read_text())["scenes"].items()
              if e["status"] == "failed"}

    def fake_item(raw, base, item: Item):
        from goalgrasp_data.dataset.build import Failure

        if item.scene_id in failed:
            return Failure(item.scene_id, item.index, failed[item.scene_id]["reason"])
        r = recs[item.scene_id]
        return SceneRecord(r.scene_id, r.index, dict(r.attrs), r.arrays)

    monkeypatch.setattr(runner_mod, "process_item", fake_item)
    real_replace = os.replace
    p = load_pipeline(pipe)
    count = {"n": 0}

    def counting(a, b):
        count["n"] += 1
        return real_replace(a, b)

    monkeypatch.setattr(os, "replace", counting)
    build_dataset(p, tmp_path / "count", progress=False)
    total = count["n"]
    assert total >= 10
    for k in range(total):
        out = tmp_path / f"crash{k}"
        seen = {"n": 0}

        def dying(a, b, k=k, seen=seen):
            seen["n"] += 1
            if seen["n"] == k + 1:
                raise Crash()
            return real_replace(a, b)

        monkeypatch.setattr(os, "replace", dying)
        with pytest.raises(Crash):
            build_dataset(p, out, progress=False)
        monkeypatch.setattr(os, "replace", real_replace)
        build_dataset(p, out, progress=False)
        assert_same_dataset(ref, out)
        shutil.rmtree(out)


def test_process_pool_equals_serial(tiny, tmp_path):
    pipe, ref, _ = tiny
    out = tmp_path / "pool"
    res = subprocess.run(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(out), "--workers", "2",
                               "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert_same_dataset(ref, out)


def test_ray_executor_equals_serial(tiny, tmp_path):
    pytest.importorskip("ray")
    pipe, ref, _ = tiny
    out = tmp_path / "ray"
    res = subprocess.run(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(out), "--workers", "2",
                               "--executor", "ray", "--quiet"], cwd=REPO, capture_output=True, text=True,
                         timeout=600, env=dict(os.environ, RAY_USAGE_STATS_ENABLED="0"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert_same_dataset(ref, out)


def test_full_disk_keeps_what_was_written_and_resumes(tiny, tmp_path):
    """A file size limit (RLIMIT_FSIZE, like a full disk for every write past it) stops the build
    with a clear error; nothing already written is lost, and a rerun completes it."""
    pipe, ref, _ = tiny
    out = tmp_path / "full"
    m = json.loads((ref / "manifest.json").read_text())
    cap = max(e.get("bytes", 0) for e in m["scenes"].values()) + 200_000
    assert cap < m["shards"][0]["bytes"]          # room for any staged scene, not for the first shard

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (cap, cap))

    res = subprocess.run(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(out), "--quiet"],
                         cwd=REPO, capture_output=True, text=True, timeout=600, preexec_fn=limit)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "disk full" in res.stderr and "rerun the same command to resume" in res.stderr
    m = json.loads((out / "manifest.json").read_text())
    staged = [s for s, e in m["scenes"].items() if e["status"] == "staged"]
    assert staged and all((out / "staging" / f"{s}.h5").is_file() for s in staged)
    assert not list(out.rglob(".*.partial-*"))
    build_dataset(load_pipeline(pipe), out, progress=False)
    assert_same_dataset(ref, out)


# -- captures --------------------------------------------------------------------------------------
def test_capture_folder_with_broken_scenes(tmp_path, catalogue):
    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    caps = tmp_path / "captures"
    for i in range(2):
        scene, meshes = make_scene(catalogue, SynthConfig(), seed=21, index=i, mix="single")
        write_capture(scene, caps / f"cap_{i}", meshes=meshes)
    shutil.copytree(caps / "cap_1", caps / "cap_2")
    (caps / "cap_2" / "rgb.png").write_bytes(b"not a png")               # corrupt image
    shutil.copytree(caps / "cap_1", caps / "cap_3")
    (caps / "cap_3" / "camera.json").unlink()                             # no intrinsics
    pipe = write_pipeline(tmp_path / "cfg", source={"kind": "captures", "path": "../captures"}, boxes="gt")
    rep = build_dataset(load_pipeline(pipe), tmp_path / "ds", progress=False)
    assert sorted(rep.built) == ["cap_0", "cap_1"]
    assert set(rep.failed) == {"cap_2", "cap_3"}
    assert "rgb.png" in rep.failed["cap_2"] and "camera.json" in rep.failed["cap_3"]
    assert str(tmp_path) not in json.dumps(rep.failed)            # no machine paths in the manifest
    info = dataset_info(tmp_path / "ds")
    assert info["scenes"]["failed"] == 2 and "cap_2" in info["failures"]
    attrs, a = DatasetReader(tmp_path / "ds").scene("cap_0")
    assert attrs["source"] == "capture" and attrs["box_source"] == "gt"
    assert "grasps/quality/success" in a               # meshes in the capture: analytic quality too
    assert validate_dataset(tmp_path / "ds") == []
    # novel-object split: scenes holding a novel category form their own split, whole
    novel = a["objects/category"][0].decode()
    pipe2 = write_pipeline(tmp_path / "cfg2", source={"kind": "captures", "path": "../captures"}, boxes="gt",
                           splits={"fractions": {"train": 1, "val": 0, "test": 0}, "novel_categories": [novel]})
    build_dataset(load_pipeline(pipe2), tmp_path / "ds2", progress=False)
    r2 = DatasetReader(tmp_path / "ds2")
    for sid in r2.scene_ids:
        at, arr = r2.scene(sid)
        cats = {c.decode() for c in arr["objects/category"]} | {c.decode() for c in arr["gt_objects/category"]}
        assert at["split"] == ("novel" if novel in cats else "train")
    from goalgrasp_data.dataset.loader import ObjectDataset

    objs = ObjectDataset(tmp_path / "ds2", split="novel")
    assert len(objs) >= 1 and all(r2.scene(s)[0]["split"] == "novel" for s in objs.scene_ids)


# -- validate, versions ----------------------------------------------------------------------------
def _copy(tiny, tmp_path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(tiny[1], out)
    return out


def test_validate_finds_a_changed_value(tiny, tmp_path):
    out = _copy(tiny, tmp_path)
    r = DatasetReader(out)
    sid = next(s for s in r.scene_ids if len(r.scene(s)[1]["grasps/width"]))
    shard = r.shard_of(sid)
    r.close()
    with h5py.File(shard, "r+") as f:
        f["scenes"][sid]["grasps/width"][0] += 0.001
    problems = validate_dataset(out)
    assert any(sid in p and "hash" in p for p in problems)
    res = subprocess.run(GG + ["validate", str(out)], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 1
    res = subprocess.run(GG + ["validate", str(out), "--json"], cwd=REPO, capture_output=True, text=True)
    doc = json.loads(res.stdout)                       # stdout holds the JSON and nothing else
    assert res.returncode == 1 and doc["valid"] is False and doc["problems"] == problems


def test_check_arrays_invariants(tiny):
    r = DatasetReader(tiny[1])
    sid = next(s for s in r.scene_ids if len(r.scene(s)[1]["grasps/pose"]) > 3)
    _, a = r.scene(sid)
    r.close()
    assert check_arrays(a, sid, (0.0, 0.084)) == []
    b = dict(a, **{"grasps/pose": a["grasps/pose"].copy()})
    b["grasps/pose"][0, :3, 0] *= 2.0
    assert any("orthonormal" in p for p in check_arrays(b, sid))
    b = dict(a, **{"objects/grasp_offsets": a["objects/grasp_offsets"] + 1})
    assert any("grasp_offsets" in p for p in check_arrays(b, sid))
    b = dict(a, **{"grasps/width": a["grasps/width"].copy(), "grasps/filter_bits": np.zeros_like(a["grasps/filter_bits"])})
    b["grasps/width"][1] = 0.2
    assert any("stroke" in p for p in check_arrays(b, sid, (0.0, 0.084)))
    b = dict(a, **{"grasps/score": a["grasps/score"].copy()})
    b["grasps/score"][2] = np.nan
    assert any("NaN" in p for p in check_arrays(b, sid))
    b = {k: v for k, v in a.items() if k != "grasps/d1"}
    assert any("grasps/d1: missing" in p for p in check_arrays(b, sid))
    b = dict(a, **{"grasps/kind": a["grasps/kind"].astype(np.int64)})
    assert any("dtype" in p for p in check_arrays(b, sid))


def test_validate_refuses_a_camera_below_its_table(tiny, tmp_path):
    # an upside-down table_from_cam (the camera 0.46 m under its table) was accepted
    out = _copy(tiny, tmp_path)
    r = DatasetReader(out)
    sid = r.scene_ids[0]
    _, a = r.scene(sid)
    shard = r.shard_of(sid)
    r.close()
    assert check_arrays(a, sid) == []
    flip = np.diag([1.0, -1.0, -1.0, 1.0])                  # the table turned over: z points away
    T = flip @ a["camera/table_from_cam"]
    assert T[2, 3] < 0
    assert any(sid in p and "below its table" in p for p in check_arrays(dict(a, **{"camera/table_from_cam": T}), sid))
    with h5py.File(shard, "r+") as f:
        f["scenes"][sid]["camera/table_from_cam"][...] = T
    problems = validate_dataset(out)
    assert any(p.startswith(f"{sid}/camera/table_from_cam") and "below its table" in p for p in problems)
    res = subprocess.run(GG + ["validate", str(out)], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 1 and sid in res.stdout + res.stderr and "below its table" in res.stdout + res.stderr


@pytest.mark.parametrize("version, words", [("2.0.0", "newer"), ("0.9.0", "older")])
def test_other_schema_versions_are_refused(tiny, tmp_path, version, words):
    out = _copy(tiny, tmp_path)
    m = json.loads((out / "manifest.json").read_text())
    m["schema_version"] = version
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=words):
        DatasetReader(out)


# -- export and loaders ----------------------------------------------------------------------------
def test_export_graspnet_rows(tiny, tmp_path):
    from goalgrasp_data.dataset.export import export_graspnet

    n = export_graspnet(tiny[1], tmp_path / "gn", progress=False)
    r = DatasetReader(tiny[1])
    total = 0
    for sid in r.scene_ids:
        _, a = r.scene(sid)
        rows = np.load(tmp_path / "gn" / sid / "kinect" / "0000.npy")
        acc = a["grasps/filter_bits"] == 0
        assert rows.shape == (int(acc.sum()), 17) and rows.dtype == np.float64
        # graspnetAPI 1.2.11 grasp.py: scores [:,0], widths [:,1], heights [:,2], depths [:,3],
        # rotation_matrices [:,4:13].reshape(-1,3,3), translations [:,13:16], object_ids [:,16]
        assert np.all(np.diff(rows[:, 0]) <= 0)
        order = np.argsort(-a["grasps/score"][acc], kind="stable")
        P = a["grasps/pose"][acc][order]
        assert np.allclose(rows[:, 4:13].reshape(-1, 3, 3), P[:, :3, :3])
        assert np.allclose(rows[:, 13:16], P[:, :3, 3])
        assert np.allclose(rows[:, 1], a["grasps/width"][acc][order])
        assert np.all(rows[:, 2] == 0.02)
        assert set(rows[:, 16].astype(int)) <= set(a["objects/class_id"].tolist())
        assert np.load(tmp_path / "gn" / sid / "kinect" / "camK.npy").shape == (3, 3)
        total += len(rows)
    assert n["grasps"] == total and total > 0
    assert json.loads((tmp_path / "gn" / "categories.json").read_text()) == r.categories()
    # the command never writes over an existing export unless asked to
    npy = tmp_path / "gn" / r.scene_ids[0] / "kinect" / "0000.npy"
    before = npy.read_bytes()
    res = subprocess.run(GG + ["export", "graspnet", str(tiny[1]), "--out", str(tmp_path / "gn"), "--quiet"],
                         cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 2 and "--overwrite" in res.stderr and npy.read_bytes() == before
    res = subprocess.run(GG + ["export", "graspnet", str(tiny[1]), "--out", str(tmp_path / "gn"), "--quiet",
                               "--overwrite"], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0 and "wrote" in res.stdout and res.stderr == "", res.stderr   # no bar


def test_loaders_with_dataloader_workers(tiny):
    import torch

    from goalgrasp_data.dataset.loader import ObjectDataset, SceneDataset, collate_ragged

    out = tiny[1]
    r = DatasetReader(out)
    scenes = SceneDataset(out)
    assert len(scenes) == len(r.scene_ids)
    objs = ObjectDataset(out, max_grasps=16, points=128, sort=True)     # best 16 by score
    assert len(objs) == sum(len(r.scene(s)[1]["objects/object_id"]) for s in r.scene_ids)
    dl = torch.utils.data.DataLoader(objs, batch_size=2, num_workers=2, collate_fn=collate_ragged)
    seen = 0
    for batch in dl:
        for b in range(len(batch["scene_id"])):
            sid, j = batch["scene_id"][b], batch["object_index"][b]
            _, a = r.scene(sid)
            off = a["objects/grasp_offsets"]
            sl = slice(off[j], off[j + 1])
            acc = np.flatnonzero(a["grasps/filter_bits"][sl] == 0)
            best = acc[np.argsort(-a["grasps/score"][sl][acc], kind="stable")][:16]
            got = batch["grasps/pose"][b] if isinstance(batch["grasps/pose"], list) else batch["grasps/pose"][b]
            assert np.array_equal(got.numpy(), a["grasps/pose"][sl][best])
            pts = (batch["points"][b] if isinstance(batch["points"], list) else batch["points"][b]).numpy()
            assert pts.shape == (128, 3)
            c, s = a["objects/box_center"][j], a["objects/box_size"][j]
            if np.abs(pts).sum() > 0:            # points lie in the object's box (table frame)
                local = (pts - c) @ a["objects/box_R"][j]
                assert np.all(np.abs(local) <= s / 2 + 0.006)
            seen += 1
    assert seen == len(objs)
    dls = torch.utils.data.DataLoader(SceneDataset(out, accepted_only=True), batch_size=None, num_workers=2)
    for item in dls:
        _, a = r.scene(item["scene_id"])
        assert item["grasps/pose"].shape[0] == int((a["grasps/filter_bits"] == 0).sum())
        assert int(item["objects/grasp_offsets"][-1]) == item["grasps/pose"].shape[0]
    split = SceneDataset(out, split="train")
    assert all(r.scene(s)[0]["split"] == "train" for s in split.scene_ids)
    r.close()


def test_docs_training_example_learns(tiny):
    """docs/examples/train_grasp_scorer.py runs on a dataset and its loss goes down."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_grasp_scorer", REPO / "docs/examples/train_grasp_scorer.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    losses = mod.train(str(tiny[1]), epochs=6, workers=2)
    assert len(losses) == 6 and all(np.isfinite(losses))
    assert losses[-1] < losses[0]


def test_object_points_read_only_the_box_window(tiny):
    """``ObjectDataset(points=n)`` reads the image window its box projects into, and samples the
    same points as back-projecting the whole frame (the reference below) for every object."""
    from goalgrasp_data.dataset.loader import ObjectDataset
    from goalgrasp_data.geometry.box3d import points_in_boxes
    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.geometry.transforms import transform_points

    objs = ObjectDataset(tiny[1], points=64, seed=3)
    compared = 0
    for i in range(len(objs)):
        item = objs[i]
        g = objs.reader.group(item["scene_id"])
        j = item["object_index"]
        pts, _ = backproject(g["depth"][()], g["camera/K"][()], stride=1)
        pts = transform_points(g["camera/table_from_cam"][()], pts)
        c, s, R = (g[f"objects/box_{k}"][j:j + 1] for k in ("center", "size", "R"))
        pts = pts[points_in_boxes(pts, c, s, R, margin=0.005)[:, 0]]
        if len(pts) == 0:
            assert not item["points"].numpy().any()
            continue
        pick = np.random.default_rng([3, 0, i]).choice(   # seed, epoch 0, item
           len(pts), 64, replace=len(pts) < 64)
        np.testing.assert_allclose(item["points"].numpy(), pts[pick].astype(np.float32), atol=1e-6)
        compared += 1
    assert compared >= len(objs) // 2


def test_validate_knows_the_filter_bits(tiny, tmp_path):
    """A filter bit the shards do not name (root attribute filter_bits) is a problem ``validate``
    reports; the bits the build writes (Eq. 2-5, gripper, observed geometry) are all named."""
    out = _copy(tiny, tmp_path)
    r = DatasetReader(out)
    names = json.loads(r.root_attrs["filter_bits"])
    assert {"eq2_approach", "observed_collision", "observed_empty"} <= set(names.values())
    sid = next(s for s in r.scene_ids if len(r.scene(s)[1]["grasps/filter_bits"]))
    shards = r.shards
    r.close()
    assert validate_dataset(out) == []
    del names["128"]
    for path in shards:
        with h5py.File(path, "r+") as f:
            f.attrs["filter_bits"] = json.dumps(names)
    with h5py.File(DatasetReader(out).shard_of(sid), "r+") as f:
        fb = f["scenes"][sid]["grasps/filter_bits"]
        fb[0] = fb[0] | 128                             # the undeclared bit is used (hash problems follow too)
    problems = validate_dataset(out)
    assert any(p.startswith(f"{sid}/grasps/filter_bits: bits 128 are not named") for p in problems), problems


def test_validate_refuses_observed_bits_beside_box_bits(tiny, tmp_path):
    """From layout 1.2 the observed checks run only on box-filter survivors: the build never writes
    an observed bit beside a box bit, and ``validate`` reports a shard that does."""
    from goalgrasp_data.dataset.record import BOX_BITS, OBSERVED_BITS
    from goalgrasp_data.grasp.scene import FILTER_NAMES, OBS_COLLISION, OBS_EMPTY

    assert OBSERVED_BITS == OBS_COLLISION | OBS_EMPTY and BOX_BITS | OBSERVED_BITS == sum(FILTER_NAMES)
    out = _copy(tiny, tmp_path)
    r = DatasetReader(out)
    fbs = {s: r.scene(s)[1]["grasps/filter_bits"] for s in r.scene_ids}
    r.close()
    every = np.concatenate(list(fbs.values()))
    assert np.any(every & BOX_BITS) and not np.any((every & BOX_BITS != 0) & (every & OBSERVED_BITS != 0))
    sid = next(s for s, fb in fbs.items() if np.any(fb & BOX_BITS))
    k = int(np.flatnonzero(fbs[sid] & BOX_BITS)[0])
    with h5py.File(DatasetReader(out).shard_of(sid), "r+") as f:
        fb = f["scenes"][sid]["grasps/filter_bits"]
        fb[k] = fb[k] | OBS_COLLISION
    problems = validate_dataset(out)
    assert any(p.startswith(f"{sid}/grasps/filter_bits: 1 candidates carry an observed bit") for p in problems), problems


def test_no_grasp_wider_than_the_stroke_is_a_success_and_validate_says_so(tiny, tmp_path):
    """From layout 1.3 ``grasps/quality/success`` needs an opening within the gripper's stroke
    (84 mm, the root attribute ``gripper``): the build writes none wider as a success, and
    ``validate`` reports a shard that does."""
    out = _copy(tiny, tmp_path)
    r = DatasetReader(out)
    stroke = json.loads(r.root_attrs["gripper"])["stroke_m"][1]
    arrays = {s: r.scene(s)[1] for s in r.scene_ids}
    r.close()
    w = np.concatenate([a["grasps/width"] for a in arrays.values()])
    ok = np.concatenate([a["grasps/quality/success"] for a in arrays.values()])
    assert ok.any() and not (ok & (w > stroke)).any()
    wide = [s for s, a in arrays.items() if np.any(a["grasps/width"] > stroke)]
    sid = wide[0] if wide else next(s for s, a in arrays.items() if len(a["grasps/width"]))
    with h5py.File(DatasetReader(out).shard_of(sid), "r+") as f:
        g = f["scenes"][sid]
        if wide:
            k = int(np.flatnonzero(arrays[sid]["grasps/width"] > stroke)[0])
        else:                    # this build drew no candidate wider than the stroke: make one (an Eq. 4 reject)
            k = 0
            g["grasps/width"][k] = stroke + 0.01
            g["grasps/filter_bits"][k] = g["grasps/filter_bits"][k] | 4
        g["grasps/quality/success"][k] = True
    problems = validate_dataset(out)
    assert any(p.startswith(f"{sid}/grasps/quality/success: 1 grasps wider than the gripper's stroke")
               for p in problems), problems


def test_a_last_object_without_grasps_is_stored(tmp_path, catalogue):
    """An object that gets no candidates (e.g. a detected box its generator cannot grasp) at the
    end of a scene's object list: the scene is stored with 0 grasps for it, not lost to an
    IndexError (np.add.reduceat on an offset equal to the grasp count)."""
    from dataclasses import replace as dc_replace

    from goalgrasp_data.dataset.record import check_arrays, scene_arrays
    from goalgrasp_data.grasp import GripperSpec, scene_grasps
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.grasp.scene import SceneGrasps
    from goalgrasp_data.grasp.sources import objects_from_scene
    from goalgrasp_data.scene.capture_io import read_capture
    from goalgrasp_data.synth.runner import run_synth

    run_synth(tmp_path / "s", 1, seed=3, mix=(("multi", 1.0),), progress=False)
    scene = read_capture(sorted((tmp_path / "s").glob("scene_*"))[0])
    objs, T, _ = objects_from_scene(scene, "gt")
    _, cfg = load_grasp_config()
    res = scene_grasps(objs, T, catalogue, GripperSpec(), cfg, seed=0)
    extra = dc_replace(res.objects[0], object_id=99)                     # a last object, no grasps
    sg = SceneGrasps(res.grasps, np.append(res.offsets, res.offsets[-1]), [*res.objects, extra])
    names = catalogue.names()
    shape_of = {n: str(catalogue[n].shape_class) for n in names}
    for keep in (None, np.asarray(res.grasps.extra["filter_bits"]) == 0):
        a = scene_arrays(dc_replace(scene, camera=scene.camera.with_table(T)), sg.objects, sg,
                         {n: i for i, n in enumerate(names)}, shape_of, keep=keep)
        off = a["objects/grasp_offsets"]
        assert len(off) == len(sg.objects) + 1 and off[-1] == off[-2] == len(a["grasps/pose"])
        assert check_arrays(a) == []


def test_a_pipeline_builds_with_the_completed_visible_points_boxes(tmp_path):
    """``boxes: visible-fit`` in a pipeline: every scene builds, its objects are the ground truth's
    (ids and classes), its attrs name the source, and the dataset validates."""
    pipe = write_pipeline(tmp_path / "cfg", boxes="visible-fit",
                          source={"kind": "synth", "scenes": 2, "mix": {"occluded": 1}})
    out = tmp_path / "ds"
    rep = build_dataset(load_pipeline(pipe), out, progress=False)
    assert len(rep.built) == 2 and not rep.failed, rep.failed
    r = DatasetReader(out)
    for sid in r.scene_ids:
        attrs, a = r.scene(sid)
        assert attrs["box_source"] == "visible-fit"
        gt = dict(zip(a["gt_objects/object_id"].tolist(), a["gt_objects/category"].tolist(), strict=True))
        ours = dict(zip(a["objects/object_id"].tolist(), a["objects/category"].tolist(), strict=True))
        assert len(ours) >= 2 and all(gt[k] == c for k, c in ours.items())
    r.close()
    assert validate_dataset(out) == []


def test_the_layout_readme_is_the_one_its_spec_writes():
    """schemas/dataset/README.md is generated from hdf5.v1.json (docs/figures/dataset_layout.py); a
    spec edited without rerunning the script left the README naming layout 1.1.0 for a 1.2.0 writer."""
    import runpy

    text = runpy.run_path(str(REPO / "docs" / "figures" / "dataset_layout.py"))["TEXT"]
    assert (REPO / "schemas" / "dataset" / "README.md").read_text() == text, \
        "run .venv/bin/python docs/figures/dataset_layout.py"
