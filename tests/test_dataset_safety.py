"""A dataset is never lost: a lost or stale manifest, two writers, kill -9, damaged shards and
failed scenes, on a real 3-scene build (real HDF5 files, real processes, the shipped RCV model).
The reference is an uninterrupted build; every probe ends with every array identical to it."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_dataset import GG, REPO, all_arrays, assert_same_dataset, write_pipeline

from goalgrasp_data.dataset.pipeline import load_pipeline
from goalgrasp_data.dataset.reader import DatasetReader, dataset_info, validate_dataset  # noqa: F401
from goalgrasp_data.dataset.record import SCHEMA_VERSION, content_hash
from goalgrasp_data.dataset.runner import build_dataset
from goalgrasp_data.dataset.store import LOCK, DatasetError, DatasetLock
from goalgrasp_data.errors import ConfigError

ENV = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """Reference: an uninterrupted build of 3 scenes, shard_mb 2 -> a closed shard of 2 scenes and
    an open one of 1 (images gzip-compressed: a scene is 1.2-1.5 MB on disk)."""
    base = tmp_path_factory.mktemp("safety")
    pipe = write_pipeline(base / "cfg", source={"kind": "synth", "scenes": 3, "mix": {"single": 1, "multi": 1},
                                                "multi_objects": [2, 3]}, store={"shard_mb": 2.0, "compression": "lzf"})
    out = base / "ref"
    rep = build_dataset(load_pipeline(pipe), out, progress=False)
    assert sorted(rep.built) == ["scene_000000", "scene_000001", "scene_000002"] and not rep.failed
    m = json.loads((out / "manifest.json").read_text())
    assert [s["scenes"] for s in m["shards"]] == [["scene_000000", "scene_000001"], ["scene_000002"]]
    return pipe, out


def copy_of(ref, tmp_path, name="ds") -> Path:
    import shutil

    out = tmp_path / name
    shutil.copytree(ref[1], out)
    return out


def gg(*args, **kw):
    return subprocess.run(GG + [str(a) for a in args], cwd=REPO, capture_output=True, text=True, env=ENV,
                          timeout=kw.pop("timeout", 600), **kw)


def shard_files(ds: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((ds / "shards").glob("*.h5"))}


# -- 1. shards are the truth -----------------------------------------------------------------------
@pytest.mark.parametrize("limit", [["--limit", "0"], []])
def test_missing_manifest_is_rebuilt_from_the_shards(ref, tmp_path, limit):
    """Issue 16 finding 1: a deleted manifest plus a rerun deleted every shard."""
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    (ds / "manifest.json").unlink()
    res = gg("build-dataset", "--pipeline", pipe, "--out", ds, "--quiet", *limit)
    assert res.returncode == 0, res.stderr[-2000:]
    assert len(list((ds / "shards").glob("*.h5"))) == 2
    assert "built 0 scenes" in res.stdout and "3 already there" in res.stdout
    assert "rebuilt from the shards" in res.stderr
    assert validate_dataset(ds) == []
    assert_same_dataset(ref[1], ds)
    (ds / "manifest.json").unlink()
    res = gg("info", ds)                          # readers say what to do
    assert res.returncode == 2 and "manifest.json is missing" in res.stderr and "build-dataset" in res.stderr


def test_stale_or_corrupt_manifest_is_rebuilt_from_the_shards(ref, tmp_path):
    """The manifest of a build that started before another one finished lists no shards while
    complete shards lie on disk: the shards are adopted, nothing is rebuilt or deleted."""
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    m = json.loads((ds / "manifest.json").read_text())
    m["scenes"], m["shards"] = {}, []
    (ds / "manifest.json").write_text(json.dumps(m))
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert rep.built == [] and rep.already == 3
    assert_same_dataset(ref[1], ds)
    (ds / "manifest.json").write_text('{"schema_version": "1.1.0", "scen')          # cut short
    rep = build_dataset(load_pipeline(pipe), ds, limit=0, progress=False)
    assert rep.built == [] and any("corrupt" in n for n in rep.notes)
    assert list(ds.glob("manifest.json.corrupt-*"))                                 # kept, not deleted
    assert_same_dataset(ref[1], ds)


def test_a_shard_of_other_settings_is_refused_and_kept(ref, tmp_path):
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    (ds / "manifest.json").unlink()
    with h5py.File(ds / "shards" / "shard-00001.h5", "r+") as f:
        ident = json.loads(f.attrs["identity"])
        ident["config"]["seed"] = 4
        f.attrs["identity"] = json.dumps(ident, sort_keys=True)
    before = shard_files(ds)
    with pytest.raises(ConfigError, match=r"shard-00001.h5 was built with other settings \(seed: 4 vs 3"):
        build_dataset(load_pipeline(pipe), ds, progress=False)
    assert shard_files(ds) == before
    assert not (ds / "manifest.json").exists()


# -- 2. one writer per folder ----------------------------------------------------------------------
def wait_for_lock_holder(ds: Path, proc, pid: int, deadline_s: float = 240) -> dict:
    end = time.time() + deadline_s
    while time.time() < end and proc.poll() is None:
        try:
            d = json.loads((ds / LOCK).read_text() or "{}")
            if d.get("pid") == pid:
                return d
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"{ds / LOCK} never named pid {pid} (build exited with {proc.poll()})")


def test_a_second_build_or_export_into_a_folder_being_built_refuses(ref, tmp_path):
    """Issue 16 finding 2: two real builds into one --out. The second (and an export into that
    folder) refuses at once naming the first; the first completes as if alone."""
    pipe, _ = ref
    ds = tmp_path / "ds"
    a = subprocess.Popen(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(ds), "--quiet"], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        holder = wait_for_lock_holder(ds, a, a.pid)
        assert holder["command"] == "gg-data build-dataset" and holder["host"]
        b = gg("build-dataset", "--pipeline", pipe, "--out", ds, "--quiet", timeout=120)
        e = gg("export", "graspnet", ref[1], "--out", ds, "--overwrite", timeout=120)   # past the non-empty check
        running = a.poll() is None
    finally:
        out, err = a.communicate(timeout=600)
    assert running, "the first build finished before the second one tried"
    assert b.returncode == 2 and f"pid {a.pid}" in b.stderr and "one writer per dataset folder" in b.stderr
    assert e.returncode == 2 and f"pid {a.pid}" in e.stderr
    assert a.returncode == 0, err[-2000:]
    assert (ds / LOCK).read_text() == ""                                # released
    assert validate_dataset(ds) == []
    assert_same_dataset(ref[1], ds)


def test_lock_is_exclusive_between_processes_and_released_on_exit(tmp_path):
    with DatasetLock(tmp_path, "test holder"):
        other = subprocess.run([sys.executable, "-c", "import sys; from goalgrasp_data.dataset.store import "
                                "DatasetLock; DatasetLock(sys.argv[1], 'x').acquire()", str(tmp_path)],
                               capture_output=True, text=True, cwd=REPO)
        assert other.returncode == 1 and f"pid {os.getpid()}" in other.stderr and "test holder" in other.stderr
    DatasetLock(tmp_path, "again").acquire().release()                 # free again


def test_kill_9_leaves_a_stale_lock_that_the_next_build_takes_over(ref, tmp_path):
    pipe, _ = ref
    ds = tmp_path / "ds"
    a = subprocess.Popen(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(ds), "--quiet"], cwd=REPO,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV, start_new_session=True)
    wait_for_lock_holder(ds, a, a.pid)
    end = time.time() + 240
    while time.time() < end and a.poll() is None:
        try:
            if json.loads((ds / "manifest.json").read_text())["scenes"]:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    assert a.poll() is None, "the build finished before it could be killed"
    os.killpg(a.pid, signal.SIGKILL)
    a.wait()
    assert json.loads((ds / LOCK).read_text())["pid"] == a.pid       # the dead holder's text stays
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert rep.already >= 1 and len(rep.built) <= 2
    assert_same_dataset(ref[1], ds)


# -- 3. damaged shards ------------------------------------------------------------------------------
def flip_bytes(path: Path, sid: str, name: str, n: int = 16):
    with h5py.File(path, "r") as f:
        d = f["scenes"][sid][name]
        off = d.id.get_offset()
        if off is None:                      # chunked (a compressed image: one chunk): its bytes
            c = d.id.get_chunk_info(0)
            off, size = c.byte_offset, c.size
        else:
            size = d.id.get_storage_size()
        off += size // 2
    with open(path, "r+b") as f:
        f.seek(off)
        b = bytearray(f.read(n))
        f.seek(off)
        f.write(bytes(x ^ 0xFF for x in b))


def readers_report(ds: Path, tmp_path: Path, bad: list[str], where: str):
    """info, export, review, validate and the loaders name the damage and go on with the rest."""
    from goalgrasp_data.dataset.loader import ObjectDataset, SceneDataset

    good = [s for s in ("scene_000000", "scene_000001", "scene_000002") if s not in bad]
    v = gg("validate", ds)
    assert v.returncode == 1 and all(s in v.stdout for s in bad), v.stdout
    ex = gg("export", "graspnet", ds, "--out", tmp_path / "gn")
    assert ex.returncode == 3, ex.stderr[-2000:]
    assert all(f"damaged {s}: " in ex.stderr and where in ex.stderr for s in bad)
    assert sorted(p.name for p in (tmp_path / "gn").iterdir() if p.is_dir()) == good
    rv = gg("review", ds, "--save", tmp_path / "r.rrd")
    assert rv.returncode == 3 and all(s in rv.stderr for s in bad) and where in rv.stderr
    assert f"{len(good)} scenes" in rv.stdout
    sd = SceneDataset(ds)
    with pytest.raises(DatasetError, match=where):
        for i in range(len(sd)):
            sd[i]
    od = ObjectDataset(ds)
    with pytest.raises(DatasetError, match=where):
        for i in range(len(od)):
            od[i]


def test_truncated_shard_is_reported_and_exactly_its_scenes_rebuilt(ref, tmp_path):
    """Issue 16 finding 5: a shard truncated to half ended readers in an OSError traceback without
    the file name, and a rerun of the build did not notice."""
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    shard = ds / "shards" / "shard-00000.h5"
    os.truncate(shard, shard.stat().st_size // 2)
    info = gg("info", ds)
    assert info.returncode == 3
    assert "unreadable scene_000000" in info.stdout and "shard-00000.h5" in info.stdout
    readers_report(ds, tmp_path, ["scene_000000", "scene_000001"], "shard-00000.h5")
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert sorted(rep.built) == ["scene_000000", "scene_000001"] == sorted(rep.rebuilt)
    assert [p.name.split(".h5")[0] for p in (ds / "damaged").iterdir()] == ["shards-shard-00000"]   # kept
    assert validate_dataset(ds) == []
    assert_same_dataset(ref[1], ds)


def test_flipped_bytes_are_never_served_and_exactly_that_scene_is_rebuilt(ref, tmp_path):
    """16 flipped bytes inside a scene's depth: validate caught it, but info, review, export and
    the loader served the corrupt data with exit 0."""
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    flip_bytes(ds / "shards" / "shard-00000.h5", "scene_000001", "depth")
    readers_report(ds, tmp_path, ["scene_000001"], "shard-00000.h5: scene scene_000001")
    v = validate_dataset(ds)
    # uncompressed depth: the bytes read, their crc32 and the scene hash differ; gzip-compressed
    # depth (the default): the inflate fails, and validate names the scene as unreadable
    assert (any("crc32 of depth" in p for p in v) and any("content hash" in p for p in v)) or \
        any(p.startswith("scene_000001: cannot read") and "unreadable" in p for p in v), v
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert rep.built == ["scene_000001"] and list(rep.rebuilt) == ["scene_000001"]
    assert_same_dataset(ref[1], ds)


def test_a_damaged_first_shard_leaves_the_other_shards_readable(ref, tmp_path):
    """Issue 29 finding 6: four flipped bytes in the first shard (its global heap, which holds
    the root attributes) ended info, validate, export and review in 'OSError: Can't synchronously
    read data' (exit 1), and export wrote nothing, not even the intact shard's scene. The readers
    now name the damaged shard's scenes, read the root attributes from the intact shard, go on with
    it and exit 3 (validate 1); the build rebuilds exactly the damaged shard's scenes."""
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    shard = ds / "shards" / "shard-00000.h5"
    data = bytearray(shard.read_bytes())
    i = data.find(b"GCOL")                              # the first global heap collection
    assert i > 0
    data[i:i + 4] = bytes(x ^ 0xFF for x in data[i:i + 4])
    shard.write_bytes(bytes(data))
    info = gg("info", ds)
    assert info.returncode == 3 and "Traceback" not in info.stderr, info.stderr[-2000:]
    assert "unreadable scene_000000" in info.stdout and "shard-00000.h5" in info.stdout
    readers_report(ds, tmp_path, ["scene_000000", "scene_000001"], "shard-00000.h5")
    assert np.array_equal(np.load(tmp_path / "gn" / "scene_000002" / "kinect" / "0000.npy"),
                          np.load(export_of(ref[1], tmp_path / "gn_ref") / "scene_000002" / "kinect" / "0000.npy"))
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert sorted(rep.built) == ["scene_000000", "scene_000001"] == sorted(rep.rebuilt)
    assert validate_dataset(ds) == []
    assert_same_dataset(ref[1], ds)


def export_of(ds: Path, out: Path) -> Path:
    from goalgrasp_data.dataset.export import export_graspnet

    export_graspnet(ds, out, progress=False)
    return out


def test_a_changed_scene_attribute_fails_its_hash(ref, tmp_path):
    """Scene attributes were not hashed: target_id 1 -> 99 stayed 'valid'."""
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    with h5py.File(ds / "shards" / "shard-00001.h5", "r+") as f:
        g = f["scenes"]["scene_000002"]
        assert g.attrs["target_id"] != 99
        g.attrs["target_id"] = 99
    problems = validate_dataset(ds)
    assert problems and all("scene_000002" in p and "hash" in p for p in problems)
    assert gg("validate", ds).returncode == 1
    with pytest.raises(DatasetError, match="shard-00001.h5: scene scene_000002"):
        DatasetReader(ds).scene("scene_000002")
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert rep.built == ["scene_000002"]
    assert_same_dataset(ref[1], ds)


def test_a_lost_shard_is_rebuilt(ref, tmp_path):
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    (ds / "shards" / "shard-00001.h5").unlink()
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert rep.built == ["scene_000002"]
    assert_same_dataset(ref[1], ds)


def test_a_layout_1_0_dataset_still_validates_and_reads(ref, tmp_path):
    """Layout 1.0 hashed the arrays only: such a dataset still validates and loads; a build
    into it refuses with what to do."""
    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    m = json.loads((ds / "manifest.json").read_text())
    m["schema_version"] = "1.0.0"
    for s in m["shards"]:
        with h5py.File(ds / "shards" / s["name"], "r+") as f:
            f.attrs["schema_version"] = "1.0.0"
            del f["shard_record"]
            for sid in s["scenes"]:
                g = f["scenes"][sid]
                names = []
                g.visititems(lambda n, o, names=names: names.append(n) if isinstance(o, h5py.Dataset) else None)
                h = content_hash({n: g[n][()] for n in names})                 # the 1.0 definition
                for n in names:
                    del g[n].attrs["crc32"]                                   # 1.0 had no per-array crc32
                g.attrs["sha256"] = h
                m["scenes"][sid]["sha256"] = h
    (ds / "manifest.json").write_text(json.dumps(m))
    assert validate_dataset(ds) == []
    A = all_arrays(ds)
    assert sorted(A) == ["scene_000000", "scene_000001", "scene_000002"]
    from goalgrasp_data.dataset.loader import SceneDataset

    sd = SceneDataset(ds)
    assert np.array_equal(sd[0]["depth"].numpy(), A["scene_000000"][1]["depth"])
    sd.reader.close()
    with h5py.File(ds / "shards" / "shard-00000.h5", "r+") as f:   # a changed value that still inflates
        d = f["scenes"]["scene_000000"]["depth"]
        d[100, 100:116] = d[100, 100:116] + 0.25
    with pytest.raises(DatasetError, match="shard-00000.h5: scene scene_000000: content hash"):
        SceneDataset(ds)[0]                      # the 1.0 scene hash still guards the loader
    with pytest.raises(DatasetError, match=f"layout 1.0.0; this tool writes {SCHEMA_VERSION}.*new folder"):
        build_dataset(load_pipeline(pipe), ds, progress=False)
    with h5py.File(ds / "shards" / "shard-00001.h5", "r+") as f:
        g = f["scenes"]["scene_000002"]
        g.attrs["target_id"] = 99
    assert not [p for p in validate_dataset(ds) if "scene_000002" in p]   # 1.0 did not hash attributes


# -- 4. exit codes -----------------------------------------------------------------------------------
def test_a_build_with_failed_scenes_exits_3_and_info_names_them(tmp_path, catalogue):
    """A build with failed scenes exited 0, and info's text did not name them."""
    from goalgrasp_data.scene.capture_io import write_capture
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    caps = tmp_path / "captures"
    scene, meshes = make_scene(catalogue, SynthConfig(), seed=21, index=0, mix="single")
    write_capture(scene, caps / "cap_0", meshes=meshes)
    import shutil

    shutil.copytree(caps / "cap_0", caps / "cap_1")
    (caps / "cap_1" / "rgb.png").write_bytes(b"not a png")
    pipe = write_pipeline(tmp_path / "cfg", source={"kind": "captures", "path": "../captures"}, boxes="gt")
    res = gg("build-dataset", "--pipeline", pipe, "--out", tmp_path / "ds", "--quiet")
    assert res.returncode == 3, res.stderr[-2000:]
    assert "built 1 scenes, 1 failed" in res.stdout and "failed cap_1: " in res.stdout
    assert "1 scenes failed: cap_1" in res.stderr
    info = gg("info", tmp_path / "ds")
    assert info.returncode == 3 and "failed scenes: cap_1" in info.stdout       # docs/dataset.md: 3
    assert "not complete: 1 of 2 planned scenes built, 1 failed (cap_1" in info.stderr
    assert np.array_equal(DatasetReader(tmp_path / "ds").scene("cap_0")[1]["camera/K"], scene.camera.K)
    v = gg("validate", tmp_path / "ds")
    assert v.returncode == 3 and "valid" not in v.stdout and "1 of 2 planned scenes built, 1 failed" in v.stderr


def test_validate_of_a_dataset_with_no_built_scene_is_not_valid(tmp_path):
    """Issue 31: validate said 'valid' for a dataset of 0 built and 1 failed scene, info exited 0;
    and a capture folder whose name cannot be a scene id is left out by name."""
    caps = tmp_path / "captures"
    (caps / "cap_0").mkdir(parents=True)
    (caps / "cap_0" / "rgb.png").write_bytes(b"not a png")
    os.mkdir(os.fsencode(caps) + b"/cap\xff")                      # not UTF-8: cannot be a scene id
    pipe = write_pipeline(tmp_path / "cfg", source={"kind": "captures", "path": "../captures"}, boxes="gt")
    res = gg("build-dataset", "--pipeline", pipe, "--out", tmp_path / "ds", "--quiet")
    assert res.returncode == 3 and "built 0 scenes, 2 failed" in res.stdout
    assert "capture folder 'cap\\xff': its name cannot be a scene id" in res.stdout, res.stdout
    v = gg("validate", tmp_path / "ds")
    assert v.returncode == 3 and "not complete: 0 of 1 planned scenes built, 1 failed (cap_0" in v.stderr
    assert "valid" not in v.stdout
    vj = gg("validate", tmp_path / "ds", "--json")
    assert vj.returncode == 3 and json.loads(vj.stdout)["valid"] is False
    info = gg("info", tmp_path / "ds")
    assert info.returncode == 3 and "failed scenes: cap_0" in info.stdout


def test_ray_workers_of_a_killed_driver_stop_and_write_nothing(ref, tmp_path):
    """kill -9 of the driver of an --executor ray build: its Ray task workers (and raylet, GCS)
    exit; they never write (only the driver does, under the lock), and the next build takes the
    lock over and ends with the reference arrays."""
    pytest.importorskip("ray")
    psutil = pytest.importorskip("psutil")
    pipe, _ = ref
    ds = tmp_path / "ds"
    a = subprocess.Popen(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(ds), "--executor", "ray",
                               "--workers", "2", "--quiet"], cwd=REPO, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env=ENV, start_new_session=True)
    seen: dict[int, str] = {}

    def descendants():
        try:
            for c in psutil.Process(a.pid).children(recursive=True):
                try:
                    seen[c.pid] = " ".join(c.cmdline()[:2]) or seen.get(c.pid, "")
                except psutil.Error:
                    pass
        except psutil.Error:
            pass

    try:
        end = time.time() + 300
        while time.time() < end and a.poll() is None:
            descendants()
            if any(cmd.startswith("ray::") and "Agent" not in cmd for cmd in seen.values()):
                break
            time.sleep(0.2)
        time.sleep(2)
        descendants()
        assert a.poll() is None, "the Ray build finished before it could be killed"
        workers = {p for p, cmd in seen.items() if "Agent" not in cmd}     # task workers, raylet, GCS
        assert any(seen[p].startswith("ray::") for p in workers)
        os.kill(a.pid, signal.SIGKILL)                                      # the driver only
        a.wait()
        end = time.time() + 120
        alive = workers
        while alive and time.time() < end:
            alive = {p for p in alive if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE}
            time.sleep(0.5)
        assert not alive, {p: seen[p] for p in alive}
    finally:
        for p in seen:                       # Ray's node agents may linger: end exactly those we saw
            try:
                psutil.Process(p).kill()
            except psutil.Error:
                pass
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert len(rep.built) + rep.already == 3
    assert_same_dataset(ref[1], ds)


# -- 5. issue 29: identities, orphans, paths, manifests, edge values --------------------------------
def staged_by(pipe: Path, ds: Path, monkeypatch, n: int = 2):
    """The folder a build of ``pipe`` leaves when it is stopped after staging ``n`` scenes and before
    packing any (as a kill -9 there does): real staged files and their manifest."""
    from goalgrasp_data.dataset.store import DatasetStore

    with monkeypatch.context() as mp:
        mp.setattr(DatasetStore, "pack", lambda self, final=False: None)
        build_dataset(load_pipeline(pipe), ds, limit=n, progress=False)
    assert sorted(p.name for p in (ds / "staging").glob("*.h5")) == [f"scene_00000{i}.h5" for i in range(n)]


def folder_bytes(ds: Path) -> dict[str, bytes]:
    return {str(p.relative_to(ds)): p.read_bytes() for p in sorted(ds.rglob("*")) if p.is_file() and p.name != LOCK}


def test_staged_scenes_of_another_pipeline_are_refused_not_adopted(ref, tmp_path, monkeypatch):
    """Issue 29 finding 3: build seed 0, stop with 3 scenes staged, delete manifest.json, build
    seed 1 into the same folder: '3 already there', exit 0, valid, scenes of seed 0. Staged files
    now carry the pipeline identity: the other pipeline's build refuses, naming the folder, the
    file and what differs, and changes nothing; the same pipeline adopts them."""
    pipe, _ = ref
    other = write_pipeline(tmp_path / "other", source=load_pipeline(pipe).source, seed=4,
                           store={"shard_mb": 2.0, "compression": "lzf"})
    ds = tmp_path / "ds"
    staged_by(other, ds, monkeypatch)
    (ds / "manifest.json").unlink()
    (ds / "staging" / ".scene_000002.h5.partial-99999").write_bytes(b"what a kill -9 left half-written")
    before = folder_bytes(ds)
    with pytest.raises(ConfigError, match=r"--out .*ds: staging/scene_000000.h5 was built with other "
                                          r"settings \(seed: 4 vs 3"):
        build_dataset(load_pipeline(pipe), ds, progress=False)
    res = gg("build-dataset", "--pipeline", pipe, "--out", ds, "--quiet")
    assert res.returncode == 2 and "staging/scene_000000.h5 was built with other settings" in res.stderr
    assert folder_bytes(ds) == before                                   # nothing adopted, moved or deleted
    (ds / "manifest.json").write_text("{")                              # a corrupt manifest stays where it is
    before = folder_bytes(ds)
    with pytest.raises(ConfigError, match="staging/scene_000000.h5 was built with other settings"):
        build_dataset(load_pipeline(pipe), ds, progress=False)
    assert folder_bytes(ds) == before
    (ds / "manifest.json").unlink()
    rep = build_dataset(load_pipeline(other), ds, progress=False)       # its own pipeline adopts them
    assert rep.already == 2 and sorted(rep.built) == ["scene_000002"]


def test_a_staged_file_without_identity_is_set_aside_and_rebuilt(ref, tmp_path, monkeypatch):
    pipe, _ = ref
    ds = tmp_path / "ds"
    staged_by(pipe, ds, monkeypatch)
    (ds / "manifest.json").unlink()
    with h5py.File(ds / "staging" / "scene_000001.h5", "r+") as f:
        del f.attrs["identity"]
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert rep.already == 1 and sorted(rep.built) == ["scene_000001", "scene_000002"]
    assert any("staging/scene_000001.h5: carries no identity attribute" in n for n in rep.notes)
    assert [p.name.split(".h5")[0] for p in (ds / "damaged").iterdir()] == ["staging-scene_000001"]   # kept
    assert_same_dataset(ref[1], ds)


def children_of(pid: int) -> dict[int, str]:
    """{pid: command line} of the live descendants of ``pid``, read from /proc."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, todo = {}, [pid]
    while todo:
        p = todo.pop()
        for c, pp in parent.items():
            if pp == p and c not in out:
                try:
                    out[c] = (Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
                except OSError:
                    out[c] = ""
                todo.append(c)
    return out


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_exit_when_the_driver_is_killed(ref, tmp_path):
    """Issue 29 finding 7: kill -9 of a --workers 2 build's driver left both pool workers and the
    resource tracker alive for good. They now exit with it (parent-death signal, and a thread
    that watches the parent), and the next build resumes to the reference arrays."""
    pipe, _ = ref
    ds = tmp_path / "ds"
    a = subprocess.Popen(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(ds), "--workers", "2", "--quiet"],
                         cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
                         start_new_session=True)
    kids: dict[int, str] = {}
    try:
        end = time.time() + 240
        while time.time() < end and a.poll() is None:
            kids = children_of(a.pid)
            if sum("spawn_main" in c for c in kids.values()) >= 2 and any("resource_tracker" in c for c in kids.values()):
                break
            time.sleep(0.1)
        time.sleep(1.0)
        kids = children_of(a.pid) or kids
        assert a.poll() is None, "the build finished before it could be killed"
        assert sum("spawn_main" in c for c in kids.values()) >= 2, kids
        os.kill(a.pid, signal.SIGKILL)                                # the driver only
        a.wait()
        end = time.time() + 60
        while time.time() < end and any(alive(p) for p in kids):
            time.sleep(0.05)
        assert not [p for p in kids if alive(p)], {p: kids[p] for p in kids if alive(p)}
    finally:
        try:
            os.killpg(a.pid, signal.SIGKILL)                          # the group this test started
        except ProcessLookupError:
            pass
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert len(rep.built) + rep.already == 3
    assert_same_dataset(ref[1], ds)


def with_scene_renamed(ds: Path, sid: str, new: str):
    """Rename scene ``sid`` to ``new`` in its shard (group, shard record) and the manifest, hashes
    intact (the scene id is no part of a scene's hash)."""
    m = json.loads((ds / "manifest.json").read_text())
    shard = m["scenes"][sid]["shard"]
    with h5py.File(ds / shard, "r+") as f:
        s = f["scenes"]
        for part in Path(new).parent.parts:                    # '../../x': groups named '..'
            s = s.require_group(part)
        f["scenes"].move(sid, new)
        rec = json.loads(bytes(f["shard_record"][()]).decode())
        rec["scenes"][new] = rec["scenes"].pop(sid)
        rec["shard"]["scenes"] = [new if x == sid else x for x in rec["shard"]["scenes"]]
        del f["shard_record"]
        f["shard_record"] = np.frombuffer(json.dumps(rec, sort_keys=True).encode(), np.uint8)
    m["scenes"][new] = m["scenes"].pop(sid)
    m["order"] = [new if x == sid else x for x in m["order"]]
    for s in m["shards"]:
        s["scenes"] = [new if x == sid else x for x in s["scenes"]]
    (ds / "manifest.json").write_text(json.dumps(m))


def test_export_never_writes_outside_out(ref, tmp_path):
    """Issue 29 finding 10: a scene id '../../x' (hash still valid) made export graspnet write
    x/kinect/0000.npy two levels above --out. Scene ids are checked where the manifest is read,
    and every export path is checked to lie inside --out."""
    from goalgrasp_data.dataset.export import inside

    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    with_scene_renamed(ds, "scene_000000", "../../x")
    out = tmp_path / "a" / "b" / "gn"
    res = gg("export", "graspnet", ds, "--out", out)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "'../../x' is not a scene id" in res.stderr and "corrupt manifest" in res.stderr
    assert not (tmp_path / "a" / "x").exists() and not (tmp_path / "x").exists()
    with pytest.raises(DatasetError, match="outside --out"):
        inside(out, "..", "..", "x")
    with pytest.raises(DatasetError, match="outside --out"):
        inside(out, "/etc")
    assert inside(out, "scene_000001", "kinect") == (out / "scene_000001" / "kinect").resolve()
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)       # the build sets the shard aside
    assert sorted(rep.built) == ["scene_000000", "scene_000001"] and list((ds / "damaged").iterdir())
    assert_same_dataset(ref[1], ds)


def test_scene_ids_are_one_path_component():
    """What a manifest, a shard record and a captures folder may name a scene: one path component
    (spaces and other scripts fine), never one that leaves its folder or cannot be a file name."""
    from goalgrasp_data.dataset.store import is_scene_id

    good = ["scene_000001", "cap_0", "my capture", "Küche-2", "カップ", "a..b", "-x", "x" * 200]
    bad = ["../../x", "..", ".", ".hidden", "a/b", "/etc", "a\\b", "a\nb", "abc\n", "a\x00b", "cap\udcff", "",
           "x" * 201, "カ" * 67, 5, None, ["x"]]
    assert [s for s in good if not is_scene_id(s)] == []
    assert [s for s in bad if is_scene_id(s)] == []


MANIFEST_EDITS = {
    "a scene entry that is not an object": lambda m: m["scenes"].__setitem__("scene_000001", 5),
    "no identity": lambda m: m.pop("identity"),
    "a shard entry that is text": lambda m: m["shards"].__setitem__(0, "shard-00000.h5"),
    "a status that is a number": lambda m: m["scenes"]["scene_000002"].__setitem__("status", 7),
    "NaN bytes": lambda m: m["scenes"]["scene_000002"].__setitem__("bytes", float("nan")),
}


@pytest.mark.parametrize("edit", sorted(MANIFEST_EDITS))
def test_a_malformed_manifest_is_reported_and_rebuilt(ref, tmp_path, edit):
    """Issue 29 finding 15: malformed manifests gave AttributeError / KeyError / TypeError
    tracebacks in every reader and in the build. Readers now say what is wrong and what to do; the
    build keeps the file aside and rebuilds the manifest from the shards."""
    from goalgrasp_data.dataset.export import export_graspnet
    from goalgrasp_data.dataset.loader import ObjectDataset, SceneDataset

    pipe, _ = ref
    ds = copy_of(ref, tmp_path)
    m = json.loads((ds / "manifest.json").read_text())
    MANIFEST_EDITS[edit](m)
    (ds / "manifest.json").write_text(json.dumps(m))
    for read in (DatasetReader, validate_dataset, dataset_info, SceneDataset, ObjectDataset,
                 lambda d: export_graspnet(d, tmp_path / "gn", progress=False)):
        with pytest.raises(DatasetError, match=r"manifest.json: corrupt manifest \(.*rerun the `gg-data build-dataset`"):
            read(ds)
    if edit == "no identity":
        res = gg("info", ds)
        assert res.returncode == 2 and "corrupt manifest (identity: missing" in res.stderr, res.stderr
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert rep.built == [] and rep.already == 3 and any("was corrupt" in n for n in rep.notes)
    assert len(list(ds.glob("manifest.json.corrupt-*"))) == 1                      # kept, not deleted
    assert validate_dataset(ds) == []
    assert_same_dataset(ref[1], ds)


MORE_MANIFESTS = {
    "a list": lambda m: [m],
    "scenes a list": lambda m: dict(m, scenes=list(m["scenes"])),
    "shards an object": lambda m: dict(m, shards={"0": m["shards"][0]}),
    "order a number": lambda m: dict(m, order=3),
    "order leaving the folder": lambda m: dict(m, order=["../x"]),
    "a scene without index": lambda m: m["scenes"]["scene_000000"].pop("index") and m,
    "a done scene without shard": lambda m: m["scenes"]["scene_000000"].__setitem__("shard", None) or m,
    "a shard path out of the folder": lambda m: m["scenes"]["scene_000000"].__setitem__("shard", "../../etc/x.h5")
    or m,
    "a shard entry without closed": lambda m: m["shards"][0].pop("closed") and m,
    "a shard name out of the folder": lambda m: m["shards"][0].__setitem__("name", "../x.h5") or m,
    "schema_version a number": lambda m: dict(m, schema_version=1.3),
    "identity config text": lambda m: dict(m, identity={"config": "x", "files": {}}),
    "objects a string": lambda m: m["scenes"]["scene_000000"].__setitem__("objects", "3") or m,
}


def test_every_reader_names_a_malformed_manifest(ref, tmp_path):
    """Issue 29 finding 15, more shapes of damage: every reader raises the named 'corrupt manifest'
    error (no AttributeError, KeyError or TypeError), and so do a manifest nested 100000 deep and
    one that is not UTF-8."""
    from goalgrasp_data.dataset.export import export_graspnet
    from goalgrasp_data.dataset.loader import ObjectDataset, SceneDataset

    ds = copy_of(ref, tmp_path)
    good = (ds / "manifest.json").read_text()
    texts = {k: json.dumps(edit(json.loads(good))) for k, edit in MORE_MANIFESTS.items()}
    texts["nested 100000 deep"] = "[" * 100000 + "]" * 100000
    texts["not UTF-8"] = None                                    # written as bytes below
    readers = (DatasetReader, validate_dataset, dataset_info, SceneDataset, ObjectDataset,
               lambda d: export_graspnet(d, tmp_path / "gn", progress=False))
    for what, text in texts.items():
        if text is None:
            (ds / "manifest.json").write_bytes(good.encode().replace(b'"scene_000000"', b'"scene_\xff"'))
        else:
            (ds / "manifest.json").write_text(text)
        for read in readers:
            with pytest.raises(DatasetError, match=r"manifest.json: corrupt manifest \("):
                read(ds)
        assert not (tmp_path / "gn").exists(), what


@pytest.mark.parametrize("field, value, words", [
    ("seed", 100000000000000000000000, "seed: 100000000000000000000000 is outside the range"),
    ("seed", 2**63, "seed: 9223372036854775808 is outside the range"),
    ("store.shard_mb", float("inf"), "store.shard_mb: inf is not a finite number"),
    ("store.shard_mb", 1e9, "store/shard_mb: 1000000000.0 is more than the maximum of 1000000"),
    ("splits.fractions.train", float("nan"), "splits.fractions.train: nan is not a finite number"),
    ("source.mix.single", float("inf"), "source.mix.single: inf is not a finite number"),
    ("source.scenes", 10**12, "source/scenes: 1000000000000 is more than the maximum of 10000000"),
])
def test_pipeline_edge_values_are_refused_at_load(tmp_path, field, value, words):
    """Issue 29 finding 16: seed 1e23 staged then failed packing on every rerun, shard_mb .inf
    gave an OverflowError and left a folder with .lock, fractions.train .nan was written as NaN
    into manifest.json. They are refused when the pipeline is read, naming the field."""
    from test_dataset import PIPE

    raw = json.loads(json.dumps(PIPE))
    *path, last = field.split(".")
    d = raw
    for k in path:
        d = d.setdefault(k, {})
    d[last] = value
    if last == "train":
        d.update(val=0.2, test=0.2)
    p = tmp_path / "pipe.yaml"
    import yaml

    p.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=re.escape(words)):
        load_pipeline(p)
    res = gg("build-dataset", "--pipeline", p, "--out", tmp_path / "ds", "--quiet") if field == "store.shard_mb" \
        and value == float("inf") else None
    if res is not None:
        assert res.returncode == 2 and words in res.stderr and "Traceback" not in res.stderr
        assert not (tmp_path / "ds").exists()


def test_a_build_that_stops_at_once_leaves_no_folder(ref, tmp_path):
    """A build refused after taking the folder's lock (a grasp config that cannot be read) leaves
    no new folder with a .lock behind."""
    pipe, _ = ref
    p = load_pipeline(pipe)
    bad = tmp_path / "grasp.yaml"
    bad.write_text("gripper: [1, 2")
    from goalgrasp_data.dataset.pipeline import Pipeline

    q = Pipeline(dict(p.raw, grasp_config=str(bad)), p.base, p.path, p.store, p.splits)
    with pytest.raises(ConfigError):
        build_dataset(q, tmp_path / "new", progress=False)
    assert not (tmp_path / "new").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("a user's file")
    with pytest.raises(ConfigError):
        build_dataset(q, tmp_path / "mine", progress=False)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "a user's file"


def test_json_writes_refuse_nan():
    from goalgrasp_data.dataset.store import dump_json, parse_json

    with pytest.raises(ValueError):
        dump_json({"x": float("nan")})
    with pytest.raises(ValueError, match="NaN is not a JSON number"):
        parse_json('{"x": NaN}')


def test_a_shard_that_points_h5py_at_other_files_is_never_read(ref, tmp_path):
    """HDF5 external storage and external links make h5py read files the dataset does not hold:
    a scene group that is an ExternalLink to a copy of itself (its hash would still match) and a
    dataset whose bytes live in another file are refused by scene, and nothing of those files is
    served."""
    import shutil

    ds = copy_of(ref, tmp_path)
    shard = ds / "shards" / "shard-00000.h5"
    other = tmp_path / "elsewhere.h5"
    shutil.copyfile(shard, other)
    secret = tmp_path / "secret.bin"
    with h5py.File(shard, "a") as f:
        del f["scenes"]["scene_000000"]
        f["scenes"]["scene_000000"] = h5py.ExternalLink(str(other), "/scenes/scene_000000")
        g = f["scenes"]["scene_000001"]
        names = []
        g.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) and o.dtype == np.uint8
                     and o.ndim >= 2 else None)
        name = names[0]
        shape, n = g[name].shape, int(np.prod(g[name].shape))
        secret.write_bytes(bytes(range(256)) * (n // 256 + 1))
        del g[name]
        g.create_dataset(name, shape=shape, dtype=np.uint8, external=[(str(secret), 0, n)])
    # without the check both read: the link opens the copy, the dataset the secret file
    with h5py.File(shard, "r") as f:
        assert f["scenes"]["scene_000000"].file.filename == str(other)
        assert f["scenes"]["scene_000001"][name][()].ravel()[:3].tolist() == [0, 1, 2]
    r = DatasetReader(ds)
    with pytest.raises(DatasetError, match="ExternalLink"):
        r.scene("scene_000000")
    with pytest.raises(DatasetError, match="in other files"):
        r.scene("scene_000001")
    with pytest.raises(DatasetError, match="in other files"):
        r.scene("scene_000001", verify=False)
    attrs, arrays = r.scene("scene_000002")                     # the other shard is served
    assert arrays
    v = gg("validate", ds)
    assert v.returncode == 1 and "scene_000000" in v.stdout and "scene_000001" in v.stdout, v.stdout
