"""The on-disk template cache (``synth.templates``): scenes are the same with and without it,
entries are written atomically, and a bad entry is rebuilt, never trusted."""

import threading

import numpy as np
import pytest

from goalgrasp_data.scene.capture_io import gt_to_json
from goalgrasp_data.synth import templates as T
from goalgrasp_data.synth.compose import SynthConfig, make_scene


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache folder for this test, and no templates in memory (before and after)."""
    monkeypatch.setenv("GG_DATA_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv(T.CACHE_ENV, raising=False)
    T.clear_memory_cache()
    yield tmp_path / "cache" / "templates"
    T.clear_memory_cache()


def _entries(folder):
    return sorted(folder.glob("*.npz")) if folder.is_dir() else []


def _same_template(a, b):
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    np.testing.assert_array_equal(a.rest_from_obj, b.rest_from_obj)
    np.testing.assert_array_equal(a.rest_probs, b.rest_probs)
    assert a.scale_range == b.scale_range and a.params == b.params


def test_scenes_identical_without_cold_and_warm_cache(cache, catalogue, monkeypatch):
    cfg = SynthConfig()
    idx = (0, 1)

    def scenes():
        return [make_scene(catalogue, cfg, seed=21, index=i)[0] for i in idx]

    monkeypatch.setenv(T.CACHE_ENV, "off")                 # the old path: built in memory, nothing on disk
    off = scenes()
    assert _entries(cache) == []
    monkeypatch.delenv(T.CACHE_ENV)
    T.clear_memory_cache()
    built0, loaded0 = T.STATS["built"], T.STATS["loaded"]
    cold = scenes()                                       # builds what the scenes draw, writes it
    n_built = T.STATS["built"] - built0
    assert n_built > 0 and len(_entries(cache)) == n_built
    assert n_built < len(catalogue.names()) * T.N_VARIANTS           # only the drawn templates
    drawn = {o.category for s in cold for o in s.gt.objects}
    assert drawn <= {p.name.rsplit("-v", 1)[0] for p in _entries(cache)}
    T.clear_memory_cache()                                # a second process: everything from disk
    warm = scenes()
    assert T.STATS["built"] - built0 == n_built and T.STATS["loaded"] - loaded0 == n_built
    for a, b, c in zip(off, cold, warm, strict=True):
        for x in (b, c):
            np.testing.assert_array_equal(a.rgb, x.rgb)
            np.testing.assert_array_equal(a.depth, x.depth)
            np.testing.assert_array_equal(a.instance_mask, x.instance_mask)
            assert gt_to_json(a.gt) == gt_to_json(x.gt)


def _one_entry(cache, catalogue, name="large_box", variant=3):
    cat = catalogue[name]
    ref = T._make_template(cat, variant)
    T.template(cat, variant)
    (path,) = _entries(cache)
    T.clear_memory_cache()
    return cat, ref, path


def _rewrite(path, **changes):
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    a.update(changes)
    with open(path, "wb") as f:
        np.savez(f, **a)


@pytest.mark.parametrize("damage", ["truncated", "garbage", "tampered", "wrong_shape", "pickled", "other_key"])
def test_a_bad_entry_is_rebuilt_never_trusted(cache, catalogue, damage):
    cat, ref, path = _one_entry(cache, catalogue)
    good = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif damage == "garbage":
        path.write_bytes(b"\x00not a zip" * 50)
    elif damage == "tampered":                           # valid file, one pose moved, old checksum
        with np.load(path, allow_pickle=False) as z:
            P = z["rest_from_obj"].copy()
        P[0, 2, 3] += 0.01
        _rewrite(path, rest_from_obj=P)
    elif damage == "wrong_shape":                        # shapes broken and the checksum made to match
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        a["rest_probs"] = a["rest_probs"][:-1]
        a["sha256"] = np.array(T._checksum(a))
        _rewrite(path, **a)
    elif damage == "pickled":                            # an object array needs pickle to load
        _rewrite(path, rest_probs=np.array([{"x": 1}], dtype=object))
    elif damage == "other_key":                          # another template's entry under this name
        other = T._to_arrays(T._make_template(cat, 4), T.cache_key(cat, 4))
        _rewrite(path, **other)
    rejected = T.STATS["rejected"]
    tpl = T.template(cat, 3)
    assert T.STATS["rejected"] == rejected + 1
    _same_template(tpl, ref)
    T.clear_memory_cache()                               # the entry was replaced by a good one
    loaded = T.STATS["loaded"]
    _same_template(T.template(cat, 3), ref)
    assert T.STATS["loaded"] == loaded + 1 and T.STATS["rejected"] == rejected + 1


def test_a_crash_while_writing_leaves_no_entry(cache, catalogue, monkeypatch):
    cat = catalogue["small_box"]

    def broken_savez(f, **arrays):
        f.write(b"PK\x03\x04 half an entry")
        raise OSError("disk full")

    monkeypatch.setattr(T.np, "savez", broken_savez)
    tpl = T.template(cat, 0)                              # the template itself is still returned
    assert tpl.rest_probs.sum() == pytest.approx(1.0)
    assert not cache.exists() or not list(cache.iterdir())          # no entry, no temporary file
    monkeypatch.undo()
    monkeypatch.setenv("GG_DATA_CACHE", str(cache.parent))
    T.clear_memory_cache()
    T.template(cat, 0)
    assert len(_entries(cache)) == 1 and not list(cache.glob(".*"))


def test_concurrent_writers_leave_one_valid_entry(cache, catalogue):
    cat = catalogue["small_box"]
    key = T.cache_key(cat, 1)
    arrays = T._to_arrays(T._make_template(cat, 1), key)
    path = T._entry_path(cache, cat, 1, key)
    go = threading.Barrier(6)
    errors = []

    def writer():
        go.wait()
        try:
            for _ in range(5):
                T._write_atomic(path, arrays)
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=writer) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert _entries(cache) == [path] and not list(cache.glob(".*"))
    with np.load(path, allow_pickle=False) as z:
        _same_template(T._from_arrays(z, cat, 1, key), T._make_template(cat, 1))


def test_unwritable_cache_folder_costs_only_the_rebuild(tmp_path, catalogue, monkeypatch):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv("GG_DATA_CACHE", str(blocker))
    T.clear_memory_cache()
    try:
        tpl = T.template(catalogue["small_box"], 2)
    finally:
        T.clear_memory_cache()
    _same_template(tpl, T._make_template(catalogue["small_box"], 2))


def test_the_key_follows_the_catalogue_entry(catalogue):
    from dataclasses import replace

    cat = catalogue["mug"]
    k = T.cache_key(cat, 0)
    assert k == T.cache_key(replace(cat, colours=((0.1, 0.2, 0.3),)), 0)   # colours do not shape it
    assert k != T.cache_key(cat, 1)
    assert k != T.cache_key(replace(cat, rest="any"), 0)
    bigger = dict(cat.size, height=(cat.size["height"][0], cat.size["height"][1] + 0.01))
    assert k != T.cache_key(replace(cat, size=bigger), 0)
