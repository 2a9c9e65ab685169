"""Same version + same seed -> same bytes, on any machine (docs/synth.md, "What is promised").

``tests/data/digests/synth.json`` holds a digest per scene (sha256 of ``gt.json`` as
``write_capture`` writes it, and of the depth as ``depth.png`` holds it (uint16 mm), the instance
mask and the rgb arrays) for two (seed, index) pairs of every scene kind: single, multi, occluded,
bin, clutter, the opt-in camera poses, room, tote, shelf, textured and the depth-sensor model, on small images of a
six-category catalogue (``tests/data/digests/catalogue.yaml``). Each setting regenerates them in a
fresh process with the template cache off (every stable pose recomputed there) and with what
another CPU would change: OpenBLAS's thread count (``OMP_NUM_THREADS`` 1 and 2) and kernel
(``OPENBLAS_CORETYPE``, two kernels this CPU supports), numpy's SIMD level
(``NPY_DISABLE_CPU_FEATURES``: the dispatched features off, as on an older CPU) and glibc's libm
variants (``GLIBC_TUNABLES``: no FMA, no AVX2). The build: ``build-dataset`` with ``--workers 1``,
``--workers 2`` and the Ray executor (when Ray is installed) gives the same arrays, scene by scene,
read from the shards with h5py, and its root attributes record the versions a digest depends on.
A mismatch names the setting, the scene and the array.

Where the machine itself sets ``OPENBLAS_CORETYPE`` (its CPU needs a fixed kernel, see the
environment notes), that kernel is kept in every setting and only the others vary.

After a change that is meant to change scenes, rewrite the digests (and say so in the commit):
``.venv/bin/python tests/test_reproducible.py --write``
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DIGESTS = HERE / "data" / "digests" / "synth.json"
CATALOGUE = HERE / "data" / "digests" / "catalogue.yaml"
GG = [str(Path(sys.executable).with_name("gg-data"))]
#: 128 x 112 pixels with the Kinect's field of view (fx = 504 px at 640 wide)
SMALL = dict(width=128, height=112, fx=100.8, fy=100.8, cx=63.5, cy=55.5, multi_objects=(2, 4))
KINDS = ("single", "multi", "occluded", "bin", "clutter", "camera-any", "room", "tote", "shelf", "textured",
         "depth-noise")
SCENES = ((0, 0), (7, 3))                 # (seed, index)
ARRAYS = ("gt.json", "depth", "mask", "rgb")


# ------------------------------------------------------------------------------ the generator side
def _config(kind: str):
    from goalgrasp_data.synth.compose import SynthConfig
    from goalgrasp_data.synth.rooms import DepthNoise, RoomConfig

    if kind in ("single", "multi", "occluded"):
        return SynthConfig(**SMALL), kind
    if kind == "bin":
        return SynthConfig(**SMALL, mix=(("bin", 1.0),)), None
    if kind == "clutter":
        return SynthConfig(**SMALL, clutter=True), "multi"
    if kind == "camera-any":                             # the opt-in camera poses (down, rolled, steep)
        return SynthConfig(**SMALL, camera_pose="any"), "multi"
    if kind == "depth-noise":
        return SynthConfig(**SMALL, room=RoomConfig(kinds=(("table", 1.0),), depth_noise=DepthNoise())), None
    return SynthConfig(**SMALL, room=RoomConfig(kinds=((kind, 1.0),))), None


def scene_digests(scene) -> dict:
    """sha256 of what a capture folder holds of ``scene``: gt.json's bytes, the depth as depth.png
    stores it (uint16, mm), the instance mask (uint16) and the rgb (uint8)."""
    from goalgrasp_data.scene.capture_io import gt_to_json

    h = lambda b: hashlib.sha256(b).hexdigest()                          # noqa: E731
    scale = scene.camera.depth_scale
    d = np.rint(np.nan_to_num(scene.depth, nan=0.0) * scale)
    d = np.where((d > 0) & (d <= 65535), d, 0).astype("<u2")
    return {"gt.json": h(json.dumps(gt_to_json(scene.gt), indent=1).encode()), "depth": h(d.tobytes()),
            "mask": h(np.ascontiguousarray(scene.instance_mask, "<u2").tobytes()),
            "rgb": h(np.ascontiguousarray(scene.rgb, np.uint8).tobytes())}


def versions() -> dict:
    """What a digest depends on besides the code: the package, numpy, Open3D, trimesh and the
    catalogue's bytes (the same fields a dataset's root attributes record, ``dataset.runner``)."""
    from goalgrasp_data.synth.runner import digest_versions

    return digest_versions(CATALOGUE)


def blas_state() -> dict:
    """The OpenBLAS kernel and thread count this process runs with (numpy's bundled OpenBLAS)."""
    from goalgrasp_data.synth.exact import openblas_state

    return openblas_state()


def generate() -> dict:
    """Every scene's digests, generated in this process (``{"kind/seed/index": {...}}``); a scene
    that has no layout records the error instead, which must then be the same too."""
    from goalgrasp_data.errors import GGDataError
    from goalgrasp_data.synth.catalogue import load_catalogue
    from goalgrasp_data.synth.compose import make_scene

    cat = load_catalogue(CATALOGUE)
    out = {}
    for kind in KINDS:
        cfg, mix = _config(kind)
        for seed, index in SCENES:
            try:
                scene, _ = make_scene(cat, cfg, seed, index, mix=mix)
                out[f"{kind}/{seed}/{index}"] = scene_digests(scene)
            except GGDataError as e:
                out[f"{kind}/{seed}/{index}"] = {"error": str(e)}
    return out


# -------------------------------------------------------------------------------------- settings
def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def kernels() -> list[str]:
    """Two OpenBLAS kernels this CPU runs (the most and the least capable), or the one the
    machine sets in ``OPENBLAS_CORETYPE`` (then it is not ours to change)."""
    if os.environ.get("OPENBLAS_CORETYPE"):
        return [os.environ["OPENBLAS_CORETYPE"]]
    flags = _cpu_flags()
    ks = [k for k, need in (("Haswell", {"avx2", "fma"}), ("Sandybridge", {"avx"}), ("Prescott", {"pni"}))
          if need <= flags]
    return [ks[0], ks[-1]] if ks else []


def _numpy_dispatched() -> list[str]:
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


def settings() -> dict[str, dict]:
    """name -> environment changes (None removes a variable)."""
    ks = kernels() or [None]
    k1, k2 = ks[0], ks[-1]
    base = {"GG_DATA_TEMPLATE_CACHE": "off", "OPENBLAS_NUM_THREADS": None, "GOTO_NUM_THREADS": None,
            "MKL_NUM_THREADS": None, "NPY_DISABLE_CPU_FEATURES": None, "GLIBC_TUNABLES": None}
    out = {f"OMP_NUM_THREADS=1 OPENBLAS_CORETYPE={k1}": dict(base, OMP_NUM_THREADS="1", OPENBLAS_CORETYPE=k1),
           f"OMP_NUM_THREADS=2 OPENBLAS_CORETYPE={k2}": dict(base, OMP_NUM_THREADS="2", OPENBLAS_CORETYPE=k2)}
    older = " ".join(_numpy_dispatched())
    out[f"OMP_NUM_THREADS=2 OPENBLAS_CORETYPE={k1} NPY_DISABLE_CPU_FEATURES='{older}' "
        "GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA"] = dict(
        base, OMP_NUM_THREADS="2", OPENBLAS_CORETYPE=k1, NPY_DISABLE_CPU_FEATURES=older or None,
        GLIBC_TUNABLES="glibc.cpu.hwcaps=-AVX2,-FMA")
    return out


def _env(changes: dict) -> dict:
    env = dict(os.environ)
    for k, v in changes.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


def run_setting(changes: dict, out: Path) -> dict:
    res = subprocess.run([sys.executable, __file__, "--generate", str(out)], env=_env(changes), cwd=REPO,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(out.read_text())


def mismatches(expected: dict, got: dict) -> list[str]:
    """``scene: array`` for every scene and array whose digest differs (or is missing)."""
    bad = []
    for scene in sorted(set(expected) | set(got)):
        a, b = expected.get(scene), got.get(scene)
        if a is None or b is None:
            bad.append(f"{scene}: {'not in the committed digests' if a is None else 'not generated'}")
            continue
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                bad.append(f"{scene}: {k}")
    return bad


# ------------------------------------------------------------------------------------------ tests
@pytest.fixture(scope="module")
def committed() -> dict:
    return json.loads(DIGESTS.read_text())


def test_digests_are_for_these_versions(committed):
    """The committed digests were made with the versions installed (else a difference would say
    nothing about the code)."""
    assert committed["versions"] == versions(), (
        "the digests were made with other versions; if the change is meant, rewrite them: "
        ".venv/bin/python tests/test_reproducible.py --write")
    assert sorted(committed["scenes"]) == sorted(f"{k}/{s}/{i}" for k in KINDS for s, i in SCENES)


def test_same_bytes_under_every_setting(committed, tmp_path):
    """Every scene kind, regenerated under each setting, matches the committed digests, array for
    array; the settings really ran with the kernels and thread counts they name."""
    failures, seen = [], {}
    for name, changes in settings().items():
        got = run_setting(changes, tmp_path / f"{len(seen)}.json")
        seen[name] = got["blas"]
        if changes.get("OPENBLAS_CORETYPE"):
            assert got["blas"]["kernel"] is not None
        assert got["blas"]["threads"] in (None, int(changes["OMP_NUM_THREADS"])), (name, got["blas"])
        failures += [f"{name}: {m}" for m in mismatches(committed["scenes"], got["scenes"])]
    if len(kernels()) > 1:                               # two kernels asked for, two kernels ran
        assert len({b["kernel"] for b in seen.values()}) == 2, seen
    assert not failures, "scene bytes differ from tests/data/digests/synth.json:\n" + "\n".join(failures)


# -------------------------------------------------------------------------------------- the build
def _pipeline(folder: Path) -> Path:
    import yaml

    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "pipe.yaml"
    p.write_text(yaml.safe_dump({
        "schema_version": "1.0", "name": "repro", "seed": 5,
        "source": {"kind": "synth", "scenes": 2, "mix": {"multi": 1, "occluded": 1, "bin": 1},
                   "multi_objects": [2, 2], "catalogue": str(CATALOGUE)},
        "boxes": "gt", "store": {"shard_mb": 2.0, "compression": "lzf"},
        "splits": {"fractions": {"train": 0.5, "val": 0.25, "test": 0.25}}}))
    return p


def shard_arrays(out: Path) -> dict[str, dict[str, np.ndarray]]:
    """``{scene_id: {dataset path: array}}`` of every scene in a build's shards, read with h5py."""
    import h5py

    scenes: dict[str, dict[str, np.ndarray]] = {}
    for shard in sorted((out / "shards").glob("*.h5")):
        with h5py.File(shard, "r") as f:
            for sid, g in f["scenes"].items():
                arrays = scenes.setdefault(sid, {})
                g.visititems(lambda name, obj, a=arrays: a.__setitem__(name, obj[()])
                             if isinstance(obj, h5py.Dataset) else None)
    return scenes


#: arrays of a dataset scene that synthesis makes (the rest, grasps/*, come from the grasp stages)
SYNTH_ARRAYS = ("camera/", "rgb", "depth", "instance_mask", "objects/")


def _build(pipe: Path, out: Path, args: list[str], changes: dict) -> dict:
    changes = dict(changes, GG_DATA_TEMPLATE_CACHE="off", OPENBLAS_NUM_THREADS=None)
    res = subprocess.run(GG + ["build-dataset", "--pipeline", str(pipe), "--out", str(out), "--quiet", *args],
                         env=_env(changes), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, (args, changes, res.stderr[-3000:])
    return shard_arrays(out)


def _differences(ref: dict, other: dict, name: str, only=None) -> list[str]:
    """``name: scene/array`` for each array (of those starting with one of ``only``) that differs."""
    if sorted(other) != sorted(ref):
        return [f"{name}: scenes {sorted(other)} vs {sorted(ref)}"]
    bad = []
    for sid in sorted(ref):
        for k in sorted(set(ref[sid]) | set(other[sid])):
            if only is not None and not k.startswith(only):
                continue
            a, b = ref[sid].get(k), other[sid].get(k)
            if a is None or b is None or a.dtype != b.dtype or a.shape != b.shape or not np.array_equal(
                    a, b, equal_nan=a.dtype.kind == "f"):
                bad.append(f"{name}: {sid}/{k}")
    return bad


def test_build_arrays_equal_across_workers_and_executors(tmp_path):
    """``build-dataset --workers 1`` (OpenBLAS on 2 threads), ``--workers 2`` (one thread per
    worker) and ``--executor ray`` (when Ray is installed) give equal arrays, every array of every
    scene; under the other OpenBLAS kernel the arrays synthesis makes are equal too (camera, rgb,
    depth, instance mask, objects). The root attributes record the versions a digest depends on."""
    import h5py

    pipe = _pipeline(tmp_path / "cfg")
    ks = kernels() or [None]
    ref = _build(pipe, tmp_path / "w1", ["--workers", "1"], {"OMP_NUM_THREADS": "2", "OPENBLAS_CORETYPE": ks[0]})
    assert len(ref) == 2
    runs = {"--workers 2": ["--workers", "2"]}
    try:
        import ray  # noqa: F401

        runs["--executor ray --workers 2"] = ["--workers", "2", "--executor", "ray"]
    except ImportError:
        pass
    bad = []
    for i, (name, args) in enumerate(runs.items()):
        bad += _differences(ref, _build(pipe, tmp_path / f"run{i}", args, {"OPENBLAS_CORETYPE": ks[0]}), name)
    if len(ks) > 1:
        other = _build(pipe, tmp_path / "k2", ["--workers", "1"], {"OMP_NUM_THREADS": "1", "OPENBLAS_CORETYPE": ks[-1]})
        bad += _differences(ref, other, f"--workers 1 OPENBLAS_CORETYPE={ks[-1]}", only=SYNTH_ARRAYS)
    assert not bad, "arrays differ from --workers 1's:\n" + "\n".join(bad)
    with h5py.File(sorted((tmp_path / "w1" / "shards").glob("*.h5"))[0], "r") as f:
        recorded = json.loads(f.attrs["versions"])
    assert recorded == versions()
    manifest = json.loads((tmp_path / "w1" / "manifest.json").read_text())     # and the manifest, for readers
    assert manifest["versions"] == recorded                                       # that open no shard


if __name__ == "__main__":
    if sys.argv[1:2] == ["--generate"]:
        Path(sys.argv[2]).write_text(json.dumps({"blas": blas_state(), "scenes": generate()}, indent=1, sort_keys=True))
    elif sys.argv[1:2] == ["--write"]:
        os.environ["GG_DATA_TEMPLATE_CACHE"] = "off"          # every stable pose built here, as in the test
        DIGESTS.parent.mkdir(parents=True, exist_ok=True)
        DIGESTS.write_text(json.dumps({"versions": versions(), "scenes": generate()}, indent=1, sort_keys=True) + "\n")
        print(f"wrote {DIGESTS}")
    else:
        sys.exit("usage: test_reproducible.py --write | --generate OUT.json")
