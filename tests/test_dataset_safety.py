"""A dataset is never lost: a lost or stale manifest, two writers, kill -9, damaged shards and
failed scenes, on a real 3-scene build (real HDF5 files, real processes, the shipped RCV model).
The reference is an uninterrupted build; every probe ends with every array identical to it."""

from __future__ import annotations

import json
import os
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
    """Reference: an uninterrupted build of 3 scenes, shard_mb 3 -> a closed shard of 2 scenes and
    an open one of 1."""
    base = tmp_path_factory.mktemp("safety")
    pipe = write_pipeline(base / "cfg", source={"kind": "synth", "scenes": 3, "mix": {"single": 1, "multi": 1},
                                                "multi_objects": [2, 3]})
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
        assert off is not None, "contiguous dataset expected"
        off += d.id.get_storage_size() // 2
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
    assert any("crc32 of depth" in p for p in v) and any("content hash" in p for p in v)
    rep = build_dataset(load_pipeline(pipe), ds, progress=False)
    assert rep.built == ["scene_000001"] and list(rep.rebuilt) == ["scene_000001"]
    assert_same_dataset(ref[1], ds)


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
    flip_bytes(ds / "shards" / "shard-00000.h5", "scene_000000", "depth")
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
    assert info.returncode == 0 and "failed scenes: cap_1" in info.stdout
    assert np.array_equal(DatasetReader(tmp_path / "ds").scene("cap_0")[1]["camera/K"], scene.camera.K)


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
