"""Benchmark of ``gg-data build-dataset`` and its consumers.

Run: .venv/bin/python benchmarks/bench_dataset.py [--scenes 16] [--workers 2] [--json out.json]

1. End to end: a synthetic pipeline (the tabletop-1000 settings, fewer scenes) built with a
   local pool of ``--workers`` processes: scenes per second, and where the time goes (scene
   generation and rendering, RCV, grasps, analytic quality, writing), summed over workers.
2. HDF5 writing: the built scenes written again through the store (staging file per scene, then
   packed into a shard; the default filters and three others), against a plain sequential write
   of the same array bytes to one file on the same disk (with fsync), in the same run.
   Throughput counts the uncompressed array bytes in both.
3. Loading: ``SceneDataset`` items per second (every array of the scene) against ``np.load`` of
   the same arrays saved as one ``.npy`` per array, in the same run, warm page cache for both.
   The loader checks the crc32 of every array it serves (its default, the path training runs);
   the same loader with ``verify=False`` is measured in the same run, for the cost of the check,
   with all the scene's arrays and with the default ``SCENE_FIELDS``. Also, in the same run,
   ``DatasetReader.scene`` with and without its sha256 check of the whole scene (the path of
   ``ObjectDataset``'s first item per scene, ``export`` and ``review``).

``--dataset DIR`` skips 1 and 2 and measures 3 on an existing dataset.

5. Image compression (``image_filters``): the dataset's scenes written again through the store as
   before (every dataset chunked, rgb and depth unfiltered), then with datasets of at most
   ``store.SMALL_BYTES`` contiguous and rgb and depth unfiltered, lzf and gzip (level 4, byte
   shuffle, one chunk per image; the default now), the rest lzf: bytes on disk per scene (shard
   files / scenes) and,
   in the same run, ``SceneDataset`` scenes per second (every array, crc32 checked) and
   ``ObjectDataset(points=1024)`` objects per second (one process) on each.
6. The loader a training loop runs (``loader_workers``): ``ObjectDataset(points=1024)`` through a
   torch ``DataLoader`` with ``--workers`` worker processes, shuffled, batch 32: objects per
   second over the first epoch (the workers' start and each scene's first check included) and
   over the two epochs after it, and the same with 0 workers (the main process) for the speed-up;
   then with ``--workers`` persistent workers fed by ``SceneAffineBatches`` (each worker reads
   and caches only its own scenes), serving every grasp field and only five
   (``grasp_fields``: pose, width, depth, score, quality/success).
   ``--replicate N`` measures it on N copies of the dataset's scenes (new ids, default filters).

4. Warm-up apart from the steady state (``steady_state``, keys in ``end_to_end`` and
   ``template_cache``): a worker's first scene carries its start (imports, RCV model, templates),
   so the rate is read after each worker's first scene, and 1000 scenes are extrapolated as the
   warm-up plus 1000 scenes at that rate. ``template_cache`` builds the same scenes twice more in
   the same run: with the template disk cache off (templates built in every worker, as before it
   existed) and with the cache the first build filled (``--no-cache-figures`` skips them). The
   first build starts from an empty cache folder (``GG_DATA_CACHE``, a temporary one).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def end_to_end(tmp: Path, scenes: int, workers: int) -> tuple[dict, Path]:
    import yaml

    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.runner import build_dataset

    raw = yaml.safe_load((Path(__file__).resolve().parents[1] / "pipelines" / "tabletop-1000.yaml").read_text())
    raw["source"]["scenes"] = scenes
    raw["name"] = "bench"
    raw["grasp_config"] = str(Path(__file__).resolve().parents[1] / "pipelines" / "grasp.yaml")
    (tmp / "bench.yaml").write_text(yaml.safe_dump(raw))
    p = load_pipeline(tmp / "bench.yaml")
    # the wall time includes each worker's start (imports, RCV model, templates); steady_state
    # reads the rate after it
    t0 = time.perf_counter()
    rep = build_dataset(p, tmp / "ds", workers=workers, progress=False)
    wall = time.perf_counter() - t0
    n = len(rep.built)
    per = {k: v / max(n, 1) for k, v in rep.timings.items()}
    return {"scenes": n, "failed": len(rep.failed), "workers": workers, "wall_s": wall,
            "scenes_per_s": n / wall, "per_scene_s": {**per, "write_s": rep.write_s / max(n, 1)},
            "extrapolated_1000_min": 1000 / (n / wall) / 60, **steady_state(rep, workers)}, tmp / "ds"


def steady_state(rep, workers: int) -> dict:
    """Warm-up and steady state of a build from its ``BuildReport`` (``arrival_s``, when each
    record reached the driver; ``scene_timings``). The first ``workers`` records carry the
    workers' starts; the steady rate is ``(n - workers) / (t_last - t_workers)`` (scenes per second,
    all workers together), the warm-up the wall time until the ``workers``-th record less what
    those scenes take at that rate, and ``steady_1000_min`` the warm-up plus 1000 scenes at that
    rate. ``steady_per_scene_s``: mean stage seconds (per worker) of the scenes after the warm-up."""
    t = np.asarray(rep.arrival_s, float)
    n, w = len(t), max(int(workers), 1)
    if n <= w + 1:
        return {"steady_note": f"{n} scenes: too few for a steady state with {w} workers"}
    rate = (n - w) / max(t[-1] - t[w - 1], 1e-9)
    warm = max(t[w - 1] - w / rate, 0.0)
    later = rep.scene_timings[w:]
    keys = sorted({k for d in later for k in d})
    first = rep.scene_timings[:w]
    return {"warmup_s": warm, "steady_scenes_per_s": rate, "steady_1000_min": (warm + 1000 / rate) / 60,
            "steady_per_scene_s": {k: float(np.mean([d.get(k, 0.0) for d in later])) for k in keys},
            "first_scenes_s": {k: float(np.mean([d.get(k, 0.0) for d in first])) for k in keys},
            "templates_s_total": float(sum(d.get("templates_s", 0.0) for d in rep.scene_timings))}


def template_cache(tmp: Path, scenes: int, workers: int) -> dict:
    """The same build twice more, in the same run as ``end_to_end`` (which filled the cache): with
    the template disk cache off (``GG_DATA_TEMPLATE_CACHE=off``: each worker builds every template
    it draws, the path before the cache) and warm. Wall time and ``steady_state`` of each."""
    import yaml

    from goalgrasp_data.dataset.pipeline import load_pipeline
    from goalgrasp_data.dataset.runner import build_dataset

    raw = yaml.safe_load((Path(__file__).resolve().parents[1] / "pipelines" / "tabletop-1000.yaml").read_text())
    raw["source"]["scenes"] = scenes
    raw["name"] = "bench"
    raw["grasp_config"] = str(Path(__file__).resolve().parents[1] / "pipelines" / "grasp.yaml")
    (tmp / "bench_tc.yaml").write_text(yaml.safe_dump(raw))
    p = load_pipeline(tmp / "bench_tc.yaml")
    out = {}
    for name, env in (("cache_off", "off"), ("warm_cache", None)):
        if env:
            os.environ["GG_DATA_TEMPLATE_CACHE"] = env
        try:
            t0 = time.perf_counter()
            rep = build_dataset(p, tmp / f"ds_{name}", workers=workers, progress=False)
            wall = time.perf_counter() - t0
        finally:
            os.environ.pop("GG_DATA_TEMPLATE_CACHE", None)
        shutil.rmtree(tmp / f"ds_{name}")
        out[name] = {"scenes": len(rep.built), "wall_s": wall, **steady_state(rep, workers)}
    return out


def _records_of(ds: Path):
    """``(records, root_attrs, categories)`` of every built scene of ``ds``, as a build writes them."""
    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.dataset.record import SceneRecord

    r = DatasetReader(ds)
    recs = []
    for sid in r.scene_ids:
        attrs, arrays = r.scene(sid)
        recs.append(SceneRecord(sid, int(attrs["index"]), {k: v for k, v in attrs.items() if k != "sha256"}, arrays))
    root_attrs = {k: v for k, v in r.root_attrs.items() if k != "git_commit"}
    cats = list(zip(r.categories(), ["box"] * len(r.categories()), strict=True))
    r.close()
    return recs, root_attrs, cats


def write_throughput(ds: Path, tmp: Path, compression: str, image_compression: str) -> dict:
    from goalgrasp_data.dataset.store import DatasetStore

    recs, root_attrs, cats = _records_of(ds)
    nbytes = sum(rec.nbytes for rec in recs)
    out = tmp / f"w_{compression}_{image_compression}"
    t0 = time.perf_counter()
    st = DatasetStore.open(out, {"config": {"bench": compression}, "files": {}}, root_attrs, cats,
                           [x.scene_id for x in recs], 64 * 10**6, compression, image_compression)
    t_stage = 0.0
    for rec in recs:
        t1 = time.perf_counter()
        st.stage(rec)
        t_stage += time.perf_counter() - t1
        st.pack()
    st.pack(final=True)
    ours = time.perf_counter() - t0
    raw_path = tmp / "raw.bin"
    t0 = time.perf_counter()
    with open(raw_path, "wb") as f:
        for rec in recs:
            for a in rec.arrays.values():
                f.write(np.ascontiguousarray(a).tobytes())
        f.flush()
        os.fsync(f.fileno())
    raw = time.perf_counter() - t0
    on_disk = sum(p.stat().st_size for p in (out / "shards").glob("*.h5"))
    shutil.rmtree(out)
    raw_path.unlink()
    return {"compression": compression, "image_compression": image_compression, "array_mb": nbytes / 1e6,
            "on_disk_mb": on_disk / 1e6, "ours_mb_s": nbytes / 1e6 / ours, "stage_mb_s": nbytes / 1e6 / t_stage,
            "pack_mb_s": nbytes / 1e6 / (ours - t_stage), "raw_mb_s": nbytes / 1e6 / raw, "ratio": raw / ours}


def _items_per_s(ds_, reps: int) -> float:
    n = len(ds_)
    for i in range(n):                    # warm the page cache
        ds_[i]
    t0 = time.perf_counter()
    for _ in range(reps):
        for i in range(n):
            ds_[i]
    return n * reps / (time.perf_counter() - t0)


def load_throughput(ds: Path, tmp: Path, reps: int = 10) -> dict:
    from goalgrasp_data.dataset.loader import SceneDataset
    from goalgrasp_data.dataset.reader import DatasetReader

    r = DatasetReader(ds)
    fields = sorted(r.scene(r.scene_ids[0])[1])
    npy = tmp / "npy"
    for sid in r.scene_ids:
        _, a = r.scene(sid)
        for k, v in a.items():
            p = npy / sid / (k.replace("/", "__") + ".npy")
            p.parent.mkdir(parents=True, exist_ok=True)
            np.save(p, v)
    r.close()
    ds_ = SceneDataset(ds, fields=fields)             # verify=True: the default path
    n = len(ds_)
    ours = _items_per_s(ds_, reps)
    unverified = _items_per_s(SceneDataset(ds, fields=fields, verify=False), reps)
    default_fields = _items_per_s(SceneDataset(ds), reps)
    default_unverified = _items_per_s(SceneDataset(ds, verify=False), reps)
    r = DatasetReader(ds)
    sha = {}
    for verify in (True, False):
        for sid in r.scene_ids:
            r.scene(sid, verify=verify)
        t0 = time.perf_counter()
        for _ in range(reps):
            for sid in r.scene_ids:
                r.scene(sid, verify=verify)
        sha[verify] = n * reps / (time.perf_counter() - t0)
    r.close()
    t0 = time.perf_counter()
    for _ in range(reps):
        for sid in ds_.scene_ids:
            {p.name: np.load(p) for p in (npy / sid).iterdir()}
    raw = n * reps / (time.perf_counter() - t0)
    shutil.rmtree(npy)
    return {"samples": n * reps, "ours_per_s": ours, "npy_per_s": raw, "slowdown": raw / ours,
            "all_fields": {"verified_per_s": ours, "unverified_per_s": unverified,
                           "hash_check_cost": unverified / ours},
            "default_fields": {"verified_per_s": default_fields, "unverified_per_s": default_unverified,
                               "hash_check_cost": default_unverified / default_fields},
            "scene_sha256": {"verified_per_s": sha[True], "unverified_per_s": sha[False],
                             "hash_check_cost": sha[False] / sha[True]}}


def object_points(ds: Path, points: int = 1024) -> dict:
    """``ObjectDataset`` items per second with ``points=0`` and ``points=N`` (the path a training
    loop runs), and with ``points=N`` through the whole-frame back-projection the loader used
    before (the reference, measured in the same run)."""
    from goalgrasp_data.dataset.loader import ObjectDataset
    from goalgrasp_data.geometry.box3d import points_in_boxes
    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.geometry.transforms import transform_points

    def whole_frame(self, g, j, i):
        pts, _ = backproject(g["depth"][()], g["camera/K"][()], stride=1)
        pts = transform_points(g["camera/table_from_cam"][()], pts)
        c, s, R = (g[f"objects/box_{k}"][j:j + 1] for k in ("center", "size", "R"))
        pts = pts[points_in_boxes(pts, c, s, R, margin=0.005)[:, 0]]
        pick = np.random.default_rng([self.seed, i]).choice(len(pts), self.points, replace=len(pts) < self.points) \
            if len(pts) else np.zeros(0, int)
        return pts[pick].astype(np.float32)

    def per_item(d) -> float:
        for i in range(len(d)):          # warm the shard handles
            d[i]
        t0 = time.perf_counter()
        for i in range(len(d)):
            d[i]
        return (time.perf_counter() - t0) / len(d)

    t0 = per_item(ObjectDataset(ds, points=0))
    tn = per_item(ObjectDataset(ds, points=points))
    ref = ObjectDataset(ds, points=points)
    ref._points = whole_frame.__get__(ref)
    tr = per_item(ref)
    return {"objects": len(ObjectDataset(ds)), "points": points, "ms_per_item_points0": 1e3 * t0,
            "ms_per_item_points": 1e3 * tn, "ms_per_item_whole_frame": 1e3 * tr,
            "points_over_points0": tn / t0, "whole_frame_over_window": tr / tn}


def image_filters(ds: Path, tmp: Path, reps: int = 3) -> list[dict]:
    """Size per scene and read speed with rgb and depth stored unfiltered, lzf and gzip (item 5)."""
    from goalgrasp_data.dataset.loader import ObjectDataset, SceneDataset
    from goalgrasp_data.dataset.store import DatasetStore

    recs, root_attrs, cats = _records_of(ds)
    from goalgrasp_data.dataset import store as store_mod

    out = []
    small = store_mod.SMALL_BYTES
    # "before": the writer before images were compressed (every dataset chunked, images unfiltered)
    for label, image_compression, small_bytes in (("before", "none", 0), ("none", "none", small),
                                                  ("lzf", "lzf", small), ("gzip", "gzip", small)):
        folder = tmp / f"img_{label}"
        store_mod.SMALL_BYTES = small_bytes
        try:
            st = DatasetStore.open(folder, {"config": {"bench": label}, "files": {}}, root_attrs, cats,
                                   [x.scene_id for x in recs], 64 * 10**6, "lzf", image_compression)
            t0 = time.perf_counter()
            for rec in recs:
                st.stage(rec)
                st.pack()
            st.pack(final=True)
            write_s = time.perf_counter() - t0
            st.close()
        finally:
            store_mod.SMALL_BYTES = small
        on_disk = sum(p.stat().st_size for p in (folder / "shards").glob("*.h5"))
        fields = sorted(recs[0].arrays)
        scenes_per_s = _items_per_s(SceneDataset(folder, fields=fields), reps)
        objs = ObjectDataset(folder, points=1024)
        objects_per_s = _items_per_s(objs, reps) if len(objs) else 0.0
        out.append({"writer": label, "image_compression": image_compression, "scenes": len(recs),
                    "mb_per_scene": on_disk / len(recs) / 1e6, "write_ms_per_scene": 1e3 * write_s / len(recs),
                    "scene_dataset_scenes_per_s": scenes_per_s, "object_dataset_objects_per_s": objects_per_s})
        shutil.rmtree(folder)
    base = out[0]["mb_per_scene"]
    for o in out:
        o["size_vs_before"] = o["mb_per_scene"] / base
    return out


def replicated(ds: Path, tmp: Path, copies: int) -> Path:
    """A dataset of ``copies`` copies of every scene of ``ds`` under new ids (``<id>_cNN``), written
    by the store with its default filters: enough objects for a loader's rate without a long build."""
    from goalgrasp_data.dataset.reader import DatasetReader
    from goalgrasp_data.dataset.record import SceneRecord
    from goalgrasp_data.dataset.store import DatasetStore

    r = DatasetReader(ds)
    recs = []
    for c in range(copies):
        for sid in r.scene_ids:
            attrs, arrays = r.scene(sid)
            new = f"{sid}_c{c:02d}"
            recs.append(SceneRecord(new, len(recs), {**{k: v for k, v in attrs.items() if k != "sha256"},
                                                     "scene_id": new, "index": len(recs)}, arrays))
    root_attrs = {k: v for k, v in r.root_attrs.items() if k != "git_commit"}
    cats = list(zip(r.categories(), ["box"] * len(r.categories()), strict=True))
    r.close()
    out = tmp / "replicated"
    st = DatasetStore.open(out, {"config": {"bench": "replicated"}, "files": {}}, root_attrs, cats,
                           [x.scene_id for x in recs], 64 * 10**6, "lzf", "gzip")
    for rec in recs:
        st.stage(rec)
        st.pack()
    st.pack(final=True)
    st.close()
    return out


def loader_workers(ds: Path, workers: int, epochs: int = 3, points: int = 1024) -> dict:
    """Objects per second through a ``DataLoader`` of ``ObjectDataset(points=points)`` (item 6)."""
    import torch

    from goalgrasp_data.dataset.loader import ObjectDataset, collate_ragged

    from goalgrasp_data.dataset.loader import SceneAffineBatches

    out = {"points": points, "epochs": epochs, "dataset": ds.name}
    runs = [(w, "shuffle") for w in sorted({0, workers})] + \
        ([(workers, "scene_affine"), (workers, "scene_affine_5_fields")] if workers > 0 else [])
    for w, how in runs:
        objs = ObjectDataset(ds, points=points, max_grasps=64,
                             grasp_fields=("pose", "width", "depth", "score", "quality/success")
                             if how.endswith("fields") else None)
        if how == "shuffle":
            sampler = None
            dl = torch.utils.data.DataLoader(objs, batch_size=32, shuffle=True, num_workers=w,
                                             collate_fn=collate_ragged, persistent_workers=w > 0,
                                             generator=torch.Generator().manual_seed(0))
        else:
            sampler = SceneAffineBatches(objs, 32, w)
            dl = torch.utils.data.DataLoader(objs, batch_sampler=sampler, num_workers=w, collate_fn=collate_ragged,
                                             persistent_workers=True)
        times = []
        for epoch in range(epochs):
            objs.set_epoch(epoch)
            if sampler is not None:
                sampler.set_epoch(epoch)
            t0 = time.perf_counter()
            n = sum(len(b["scene_id"]) for b in dl)
            times.append(time.perf_counter() - t0)
        out[f"workers_{w}_{how}"] = {"objects": n, "first_epoch_objects_per_s": n / times[0],
                                     "later_epochs_objects_per_s": n * (epochs - 1) / sum(times[1:])}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--dataset", default=None, help="an existing dataset: measure loading only")
    ap.add_argument("--replicate", type=int, default=0,
                    help="loader figures (6) on this many copies of the dataset's scenes (more objects)")
    ap.add_argument("--only", default=None, choices=["images", "loader"],
                    help="measure only the image filters (5) or the loader with DataLoader workers (6)")
    ap.add_argument("--no-cache-figures", action="store_true",
                    help="Skip the two extra builds (template cache off, warm) of the template_cache figures.")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=os.environ.get("GG_BENCH_TMP")) as t:
        tmp = Path(t)
        if args.only:
            if not args.dataset:
                ap.error("--only needs --dataset")
            res = {"images": image_filters(Path(args.dataset), tmp)} if args.only == "images" else \
                {"loader": loader_workers(replicated(Path(args.dataset), tmp, args.replicate) if args.replicate
                                          else Path(args.dataset), args.workers)}
            print(json.dumps(res, indent=1))
            if args.json:
                Path(args.json).write_text(json.dumps(res, indent=1))
            return
        if args.dataset:
            e2e, writes, tcache, ds = None, None, None, Path(args.dataset)
        else:
            os.environ["GG_DATA_CACHE"] = str(tmp / "cache")        # an empty cache: the first build is cold
            os.environ.pop("GG_DATA_TEMPLATE_CACHE", None)
            e2e, ds = end_to_end(tmp, args.scenes, args.workers)
            tcache = None if args.no_cache_figures else template_cache(tmp, args.scenes, args.workers)
            writes = [write_throughput(ds, tmp, c, i) for c, i in
                      (("lzf", "none"), ("lzf", "lzf"), ("gzip", "gzip"), ("none", "none"))]
        load = load_throughput(ds, tmp)
        objects = object_points(ds)
        images = image_filters(ds, tmp)
        loader = loader_workers(replicated(ds, tmp, args.replicate) if args.replicate else ds, args.workers)
    res = {"machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}",
           "end_to_end": e2e, "write": writes, "load": load, "object_points": objects, "template_cache": tcache,
           "images": images, "loader": loader}
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
