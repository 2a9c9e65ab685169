"""A command deletes or replaces only what it wrote itself (README "Conventions",
``goalgrasp_data/outputs.py``): the attacks of issue 29 (items 2, 8, 17) on real files, and every
command with an ``--out``, found by walking the command tree, against a foreign ``--out`` and an
``--out`` that is, holds or lies inside one of its inputs."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.outputs import MARKER, STAGING, OutputError, check_out, is_own_output, prepare_out
from tests.test_cli_conventions import LEAVES

BIN = Path(sys.executable).parent


def tree(*roots) -> dict:
    """{path: (kind, size, sha256)} of every entry under ``roots`` (links not followed)."""
    out = {}
    for r in roots:
        r = Path(r)
        for p in [r, *sorted(r.rglob("*"))] if r.is_dir() and not r.is_symlink() else [r]:
            if p.is_symlink():
                out[str(p)] = ("link", os.readlink(p))
            elif p.is_file():
                out[str(p)] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
            elif p.is_dir():
                out[str(p)] = ("dir",)
    return out


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def gg(*args, **kw):
    return subprocess.run([str(BIN / "gg-data"), *map(str, args)], capture_output=True, text=True, **kw)


# ------------------------------------------------------------------------------------------------
# real captures (two synthetic scenes, one with a hand-drawn labels.json), copied per test
@pytest.fixture(scope="module")
def captures(tmp_path_factory, catalogue):
    from goalgrasp_data.rcv.labels import labels_json_from_gt
    from goalgrasp_data.scene.capture_io import read_capture, write_capture
    from goalgrasp_data.synth.compose import SynthConfig, make_scene

    root = tmp_path_factory.mktemp("caps") / "caps"
    for i in range(2):
        scene, meshes = make_scene(catalogue, SynthConfig(), seed=29, index=i, mix="single")
        write_capture(scene, root / f"scene_{i:06d}", meshes=meshes)
    d = root / "scene_000000"
    doc = labels_json_from_gt(read_capture(d), np.random.default_rng(0))
    (d / "labels.json").write_text(json.dumps(doc))
    return root


@pytest.fixture
def caps(captures, tmp_path):
    dst = tmp_path / "work" / "caps"
    shutil.copytree(captures, dst)
    return dst


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.runner import build_dataset

    base = tmp_path_factory.mktemp("ds")
    raw = {"schema_version": "1.0", "name": "outsafety", "seed": 3,
           "source": {"kind": "synth", "scenes": 2, "mix": {"multi": 1}, "multi_objects": [2, 3]},
           "boxes": "gt", "store": {"shard_mb": 50}}
    (base / "p.yaml").write_text(yaml.safe_dump(raw))
    build_dataset(load_pipeline(base / "p.yaml"), base / "ds", progress=False)
    return base / "ds"


def _refused(r, *words):
    assert r.exit_code == 2, (r.exit_code, r.output, r.stderr)
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in r.stderr, r.stderr


# ------------------------------------------------------------------------------------------------
# the findings
def test_rcv_labels_out_equal_to_its_captures_is_refused_and_nothing_lost(caps):
    before = tree(caps)
    _refused(cli("rcv", "labels", caps, "--out", caps), "is the input")
    assert tree(caps) == before                       # every capture and the hand-drawn labels.json
    _refused(cli("rcv", "labels", caps, "--out", caps, "--overwrite"), "is the input")
    assert tree(caps) == before
    from goalgrasp_data.rcv.labels import write_label_set

    with pytest.raises(OutputError, match="holds the input"):
        write_label_set(sorted(caps.glob("scene_*")), caps, ["a"], inputs=[caps])
    assert tree(caps) == before


def test_rcv_train_into_an_existing_folder_needs_overwrite(caps, tmp_path):
    assert cli("rcv", "labels", caps, "--out", tmp_path / "labels").exit_code == 0
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("my notes")
    before = tree(mine)
    r = cli("rcv", "train", tmp_path / "labels", "--out", mine, "--epochs", "1", "--imgsz", "32")
    _refused(r, "--overwrite", str(mine))
    assert tree(mine) == before
    # the label set is this command's own output: rewriting it needs no --overwrite ...
    assert cli("rcv", "labels", caps, "--out", tmp_path / "labels").exit_code == 0
    assert is_own_output(tmp_path / "labels", "rcv labels")
    # ... until a file in it changed by hand: then it is the user's
    lab = next((tmp_path / "labels" / "front" / "labels").rglob("*.txt"))
    lab.write_text(lab.read_text() + "\n")
    _refused(cli("rcv", "labels", caps, "--out", tmp_path / "labels"), "--overwrite")


def test_import_ours_with_overwrite_never_replaces_the_folder_holding_its_source(caps):
    before = tree(caps)
    _refused(cli("import", caps / "scene_000000", "--from", "ours", "--out", caps, "--overwrite"), "holds the input")
    _refused(cli("import", caps / "scene_000000", "--from", "ours", "--out", caps / "scene_000000" / "meshes",
                 "--overwrite"), "lies inside the input")
    _refused(cli("import", caps / "scene_000000", "--from", "ours", "--out", caps / "scene_000000" / "copy"),
             "lies inside the input")
    assert tree(caps) == before


def test_import_generic_with_overwrite_never_replaces_the_folder_of_its_depth(caps, tmp_path):
    import cv2

    g = tmp_path / "gdir"
    g.mkdir()
    shutil.copy(caps / "scene_000000" / "rgb.png", g / "rgb.png")
    depth = cv2.imread(str(caps / "scene_000000" / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    np.save(g / "depth.npy", depth)
    np.save(g / "K.npy", np.array(json.loads((caps / "scene_000000" / "camera.json").read_text())["K"]))
    before = tree(g)
    _refused(cli("import", g / "rgb.png", "--from", "generic", "--depth", g / "depth.npy", "--intrinsics",
                 g / "K.npy", "--out", g, "--overwrite"), "holds the input")
    assert tree(g) == before                          # the float depth and the intrinsics are still there


def test_label_export_with_overwrite_never_replaces_the_folder_holding_the_captures(caps):
    parent = caps.parent
    before = tree(parent)
    _refused(cli("label-export", caps, "--format", "yolo", "--include", "all", "--out", parent, "--overwrite"),
             "holds the input")
    _refused(cli("label-export", caps, "--format", "coco", "--include", "all", "--out",
                 caps / "scene_000000" / "labels.json", "--overwrite"), "lies inside the input")
    assert tree(parent) == before


def test_build_dataset_refuses_an_out_inside_its_captures(caps, tmp_path):
    """Refused, not skipped: a dataset inside the captures folder would be read as a capture."""
    (tmp_path / "p.yaml").write_text(yaml.safe_dump({
        "schema_version": "1.0", "name": "inside", "seed": 0, "boxes": "gt",
        "source": {"kind": "captures", "path": str(caps)}}))
    before = tree(caps)
    for _ in range(2):                               # the same answer on every run
        _refused(cli("build-dataset", "--pipeline", tmp_path / "p.yaml", "--out", caps / "ds", "-q"),
                 "lies inside the input")
    assert tree(caps) == before and not (caps / "ds").exists()


def test_a_dangling_symlink_as_out_is_refused_then_replaced_itself(dataset, tmp_path):
    link = tmp_path / "gn"
    link.symlink_to(tmp_path / "nowhere")
    _refused(cli("export", "graspnet", dataset, "--out", link, "-q"), "symbolic link", "does not exist")
    assert link.is_symlink() and not (tmp_path / "nowhere").exists()
    r = cli("export", "graspnet", dataset, "--out", link, "--overwrite", "-q")
    assert r.exit_code == 0, r.stderr
    assert link.is_dir() and not link.is_symlink() and not (tmp_path / "nowhere").exists()
    assert is_own_output(link, "export graspnet")
    # an unchanged export of its own is replaced without --overwrite; no staging is left beside it
    assert cli("export", "graspnet", dataset, "--out", link, "-q").exit_code == 0
    assert not [p for p in tmp_path.iterdir() if STAGING in p.name]


def test_review_rerun_killed_keeps_the_previous_recording(dataset, tmp_path):
    """kill -9 while a rerun writes: the previous .rrd is there, byte for byte; the staging the
    killed run left is removed by the next run."""
    rrd = tmp_path / "x.rrd"
    r = gg("review", dataset, "--out", rrd, "--all", "-q")
    assert r.returncode == 0, r.stderr
    good = rrd.read_bytes()
    p = subprocess.Popen([str(BIN / "gg-data"), "review", str(dataset), "--out", str(rrd), "--all", "-q",
                          "--overwrite"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(3000):                         # until the new recording is being written
            staging = [q for q in tmp_path.iterdir() if STAGING in q.name and q.stat().st_size > 0]
            if staging or p.poll() is not None:
                break
            time.sleep(0.01)
        assert staging, "the rerun wrote no staging file beside x.rrd"
        assert rrd.read_bytes() == good               # the target is not touched while writing
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert rrd.read_bytes() == good
    r = gg("review", dataset, "--out", rrd, "-q", "--overwrite")
    assert r.returncode == 0, r.stderr
    assert rrd.read_bytes() != good                   # replaced by the finished rerun (fewer grasps drawn)
    assert not [q for q in tmp_path.iterdir() if STAGING in q.name]
    from rerun.chunk import RrdReader

    assert sum(1 for _ in RrdReader(rrd).stream()) > 0


def _can_mount(tmp_path) -> bool:
    if shutil.which("unshare") is None:
        return False
    m = tmp_path / "probe-mnt"
    m.mkdir()
    r = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {m}"], capture_output=True)
    return r.returncode == 0


def _in_small_fs(tmp_path, options: str, *args):
    """Run gg-data ARGS with a fresh tmpfs (``options``, e.g. ``size=200k`` or ``ro``) mounted at
    ``tmp_path/mnt`` in a mount namespace of its own: a real full or read-only file system."""
    mnt = tmp_path / "mnt"
    mnt.mkdir(exist_ok=True)
    cmd = (f"mount -t tmpfs -o {options} tmpfs {mnt} && {BIN / 'gg-data'} " + " ".join(f"'{a}'" for a in args)
           + f"; rc=$?; ls -A {mnt}; exit $rc")
    return subprocess.run(["unshare", "-m", "sh", "-c", cmd], capture_output=True, text=True)


@pytest.mark.parametrize("case", ["review-full", "export-full", "export-readonly", "coco-readonly"])
def test_a_full_or_read_only_disk_is_a_message_and_leaves_nothing(dataset, captures, tmp_path, case):
    if not _can_mount(tmp_path):
        pytest.skip("needs unshare and mount (root in a mount namespace) for a real small file system")
    mnt = tmp_path / "mnt"
    opts, args = {"review-full": ("size=300k", ["review", dataset, "--out", mnt / "x.rrd", "-q"]),
                  "export-full": ("size=200k", ["export", "graspnet", dataset, "--out", mnt / "gn", "-q"]),
                  "export-readonly": ("ro", ["export", "graspnet", dataset, "--out", mnt / "gn", "-q"]),
                  "coco-readonly": ("ro", ["label-export", captures, "--format", "coco", "--include", "all",
                                           "--out", mnt / "x.json"])}[case]
    r = _in_small_fs(tmp_path, opts, *args)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    assert "cannot write there" in r.stderr or "could not be written" in r.stderr, r.stderr[-2000:]
    assert ("full" in r.stderr or "free" in r.stderr) if "full" in case else "read-only" in r.stderr
    assert r.stdout.strip() == ""                     # ls -A of the small file system: nothing left there


def test_review_on_a_full_disk_answers_every_time(dataset, tmp_path):
    """About one run in five of `review --out` on a full disk hung for good (rerun's flush waited on
    a file writer that had stopped, then its exit did); four runs, each must answer with the message
    (a hang is the subprocess timeout)."""
    if not _can_mount(tmp_path):
        pytest.skip("needs unshare and mount (root in a mount namespace) for a real small file system")
    (tmp_path / "mnt").mkdir()
    for _ in range(4):
        try:
            r = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=300k tmpfs {tmp_path / 'mnt'} && "
                                f"{BIN / 'gg-data'} review '{dataset}' --out {tmp_path / 'mnt' / 'x.rrd'} -q; rc=$?; "
                                f"ls -A {tmp_path / 'mnt'}; exit $rc"], capture_output=True, text=True, timeout=240)
        except subprocess.TimeoutExpired:
            pytest.fail("review on a full disk did not answer within 240 s")
        assert r.returncode == 2 and "could not be written" in r.stderr and r.stdout.strip() == "", r.stderr[-2000:]


# ------------------------------------------------------------------------------------------------
# the rule itself
def test_check_out_rules(tmp_path):
    src = tmp_path / "src"
    (src / "sub").mkdir(parents=True)
    (src / "a.txt").write_text("a")
    for out, what in [(src, "is the input"), (tmp_path, "holds the input"), (src / "sub", "lies inside")]:
        with pytest.raises(OutputError, match=what):
            check_out(out, command="t", inputs=[src], overwrite=True)
    # a new folder inside an input: refused when the command reads the input whole
    check_out(src / "new", command="t", inputs=[src])
    with pytest.raises(OutputError, match="reads that folder whole"):
        check_out(src / "new", command="t", inputs=[src], walks=[src])
    # through a link: real paths are compared
    (tmp_path / "alias").symlink_to(src)
    with pytest.raises(OutputError, match="is the input"):
        check_out(tmp_path / "alias", command="t", inputs=[src], overwrite=True)
    with pytest.raises(OutputError, match="lies inside"):
        check_out(tmp_path / "alias" / "a.txt", command="t", inputs=[src], overwrite=True, kind="file")
    # kinds
    with pytest.raises(OutputError, match="is a file"):
        check_out(src / "a.txt", command="t", overwrite=True)
    with pytest.raises(OutputError, match="is a folder"):
        check_out(src, command="t", overwrite=True, kind="file")
    with pytest.raises(OutputError, match="--overwrite"):
        check_out(src / "a.txt", command="t", kind="file")
    check_out(src / "a.txt", command="t", kind="file", overwrite=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    check_out(empty, command="t")                     # an empty folder holds nothing to lose


def test_staged_folder_is_swapped_in_whole_and_marked(tmp_path):
    out = tmp_path / "out"
    with prepare_out(out, command="t") as tmp:
        (tmp / "f.txt").write_text("1")
    assert (out / "f.txt").read_text() == "1" and is_own_output(out, "t")
    assert not is_own_output(out, "other")            # another command's output is foreign to it
    with pytest.raises(OutputError, match="--overwrite"):
        prepare_out(out, command="other")
    with prepare_out(out, command="t") as tmp:        # its own unchanged output: replaced
        (tmp / "g.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "g.txt"]
    (out / "extra.txt").write_text("mine")            # the user added a file: now it is theirs
    assert not is_own_output(out, "t")
    with pytest.raises(OutputError, match="--overwrite"):
        prepare_out(out, command="t")
    # a failure while writing leaves the old output and no staging
    with pytest.raises(RuntimeError):
        with prepare_out(out, command="t", overwrite=True) as tmp:
            (tmp / "h.txt").write_text("3")
            raise RuntimeError("boom")
    assert (out / "extra.txt").read_text() == "mine"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_stale_staging_of_a_dead_run_is_removed(tmp_path):
    out = tmp_path / "out.json"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".out{STAGING}{dead.stdout.strip()}-deadbeef.json"
    stale.write_text("half")
    other = tmp_path / "notes.json"
    other.write_text("mine")
    with prepare_out(out, command="t", kind="file") as tmp:
        tmp.write_text("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.json", "out.json"]


# ------------------------------------------------------------------------------------------------
# every command with an --out, found by walking the command tree
#: command -> (kind of --out, how it writes: "replace" or "in place", the argv before --out, the
#: input the overwrite cases aim at); paths are relative to the test's folder (see _inputs)
SPEC = {
    "import": ("dir", "replace", ["import", "caps/c0", "--from", "ours"], "caps/c0"),
    "synth": ("dir", "in place", ["synth", "--scenes", "1", "--catalogue", "cat.yaml"], "cat.yaml"),
    "grasps": ("file", "replace", ["grasps", "caps/c0"], "caps/c0"),
    "eval-grasps": ("file", "replace", ["eval-grasps", "caps"], "caps"),
    "rcv labels": ("dir", "replace", ["rcv", "labels", "caps"], "caps"),
    "rcv train": ("dir", "replace", ["rcv", "train", "labels"], "labels"),
    "rcv convert-model": ("dir", "replace", ["rcv", "convert-model", "model", "--i-trust-this-model"], "model"),
    "rcv detect": ("file", "replace", ["rcv", "detect", "caps/c0"], "caps/c0"),
    "rcv eval": ("file", "replace", ["rcv", "eval", "caps"], "caps"),
    "build-dataset": ("dir", "in place", ["build-dataset", "--pipeline", "p.yaml", "-q"], "caps"),
    "export graspnet": ("dir", "replace", ["export", "graspnet", "ds", "-q"], "ds"),
    "review": ("file", "replace", ["review", "ds", "-q"], "ds"),
    "check-xarm": ("file", "replace", ["check-xarm", "ds", "-q"], "ds"),
    "label-export": ("dir", "replace", ["label-export", "caps", "--format", "yolo"], "caps"),
    "plane": ("file", "replace", ["plane", "caps/c0"], "caps/c0"),
}


def test_every_command_with_an_out_is_in_the_list():
    have = {n for n, c in LEAVES.items() if any("--out" in getattr(p, "opts", ()) for p in c.params)}
    assert have == set(SPEC)
    for n, (_, how, _, _) in SPEC.items():           # --overwrite wherever a command replaces
        opts = {o for p in LEAVES[n].params for o in getattr(p, "opts", ())}
        assert ("--overwrite" in opts) == (how == "replace"), n


def _inputs(tmp_path) -> Path:
    """Small stand-ins for each command's inputs (the out checks come before anything is read)."""
    root = tmp_path / "in"
    for d in ("caps", "caps/c0", "labels", "model", "ds"):
        (root / d / "inner").mkdir(parents=True)
        (root / d / "inner" / "x.txt").write_text("x")
    (root / "caps" / "c0" / "camera.json").write_text("{}")
    (root / "ds" / "manifest.json").write_text("{}")
    (root / "cat.yaml").write_text("classes: {}\n")
    (root / "p.yaml").write_text(yaml.safe_dump({"schema_version": "1.0", "name": "t", "seed": 0, "boxes": "gt",
                                                 "source": {"kind": "captures", "path": "caps"}}))
    return root


def _run(root, argv):
    cwd = os.getcwd()
    os.chdir(root)
    try:
        return cli(*argv)
    finally:
        os.chdir(cwd)


@pytest.mark.parametrize("name", sorted(SPEC))
def test_a_foreign_out_is_refused_without_overwrite(name, tmp_path):
    kind, how, argv, _ = SPEC[name]
    root = _inputs(tmp_path)
    foreign = root / ("foreign" if kind == "dir" else "foreign.json")
    if kind == "dir":
        foreign.mkdir()
        (foreign / "mine.txt").write_text("mine")
    else:
        foreign.write_text('{"mine": 1}')
    before = tree(root)
    r = _run(root, [*argv, "--out", foreign.name])
    _refused(r, "exists", foreign.name)
    assert ("--overwrite" in r.stderr) == (how == "replace"), r.stderr
    assert tree(root) == before


@pytest.mark.parametrize("where", ["equal", "parent", "inside"])
@pytest.mark.parametrize("name", sorted(SPEC))
def test_overwrite_never_touches_an_input(name, where, tmp_path):
    kind, how, argv, target = SPEC[name]
    root = _inputs(tmp_path)
    t = Path(target)
    if where == "equal":
        out = t
    elif where == "parent":
        out = t.parent if str(t.parent) != "." else Path(".")
    elif (root / t).is_dir():                         # an existing entry inside the input
        out = t / ("inner" if kind == "dir" else "inner/x.txt")
    else:
        out = t / "x"                                 # "inside" a file input
    before = tree(root)
    r = _run(root, [*argv, "--out", out, *(["--overwrite"] if how == "replace" else [])])
    _refused(r)
    # refused as an input, or by click when a folder is given where the command writes a file
    assert "input" in r.stderr or "is a directory" in r.stderr or "is a file" in r.stderr, r.stderr
    assert tree(root) == before
