"""``gg-data build-dataset``: run a pipeline into a dataset folder, serially, on a local process
pool or on Ray. Workers compute scene records and return them; only this (driver) process
writes files, while it holds the folder's lock, so the crash-safety rules of ``store`` hold for
every executor, workers need no shared disk, and a worker that outlives a killed driver has
nothing it could write.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from goalgrasp_data import __version__
from goalgrasp_data.dataset.build import Failure, capture_folders, process_block, process_item, scene_items
from goalgrasp_data.dataset.pipeline import Pipeline, config_json
from goalgrasp_data.dataset.record import SCHEMA_VERSION, unknown_categories
from goalgrasp_data.dataset.store import LOCK, SHARDS, STAGING, DatasetStore, lock_folder
from goalgrasp_data.errors import ConfigError

EXECUTORS = ("local", "ray")
#: one thread per worker for every library that would start its own pool: the workers already
#: fill the cores, and nested pools oversubscribe them (set before the worker imports numpy)
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
RAY_BLOCK = 4                    # scenes per Ray task


@dataclass
class BuildReport:
    out: Path
    planned: int
    built: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    already: int = 0
    rebuilt: dict[str, str] = field(default_factory=dict)   # damaged or lost scenes built again: why
    notes: list[str] = field(default_factory=list)          # what opening the folder repaired
    seconds: float = 0.0
    timings: dict = field(default_factory=dict)    # summed seconds per stage, over built scenes
    write_s: float = 0.0
    #: per built scene, in arrival order: seconds since the build started when its record reached
    #: the driver, and its stage timings (the steady state is read from these, benchmarks/bench_dataset.py)
    arrival_s: list = field(default_factory=list)
    scene_timings: list = field(default_factory=list)


def _root_attrs(p: Pipeline) -> tuple[dict, list[tuple[str, str]]]:
    from goalgrasp_data.grasp.graspset import KINDS
    from goalgrasp_data.grasp.io import load_grasp_config
    from goalgrasp_data.grasp.scene import FILTER_NAMES
    from goalgrasp_data.synth.catalogue import DEFAULT_CATALOGUE, load_catalogue
    from goalgrasp_data.synth.runner import digest_versions

    cat = load_catalogue(p.resolve(p.source.get("catalogue")))
    if p.source["kind"] == "synth":
        cat.require_meshes("a pipeline with a synthetic source (source.kind: synth)")
    gripper, cfg = load_grasp_config(p.resolve(p.raw.get("grasp_config")))
    rcv = None
    if p.boxes == "rcv":
        from goalgrasp_data.rcv.detect import RCVModel

        m = RCVModel(p.resolve(p.raw.get("model")))
        m.use_catalogue(cat)
        rcv = {k: m.manifest.get(k) for k in ("classes", "detect_conf", "views", "recipe") if k in m.manifest}
    attrs = {"schema_version": SCHEMA_VERSION, "generator": f"goalgrasp-data {__version__}",
             "pipeline": config_json(p), "identity": json.dumps(p.identity(), sort_keys=True),
             "seed": p.seed, "gripper": json.dumps(gripper.to_dict(), sort_keys=True),
             "grasp_config": json.dumps(asdict(cfg), sort_keys=True), "grasp_kinds": json.dumps(list(KINDS)),
             "filter_bits": json.dumps({str(k): v for k, v in FILTER_NAMES.items()}),
             "rcv_model": json.dumps(rcv, sort_keys=True), "catalogue": json.dumps(cat.record(), sort_keys=True),
             # the unknown:<shape_class> categories objects may have beside the catalogue's (class id -1)
             "unknown_categories": json.dumps(unknown_categories(), sort_keys=True),
             # the versions a scene's bytes depend on (docs/synth.md, "What is promised")
             "versions": json.dumps(digest_versions(cat.path or DEFAULT_CATALOGUE), sort_keys=True)}
    if p.raw.get("sim_verify") is not None:
        from goalgrasp_data.physics.sim import OUTCOMES, SimConfig

        attrs["sim_outcomes"] = json.dumps(list(OUTCOMES))
        attrs["sim_config"] = json.dumps(asdict(SimConfig()), sort_keys=True)
    return attrs, [(n, str(cat[n].shape_class)) for n in cat.names()]


def _serial(raw, base, items):
    for it in items:
        yield process_item(raw, base, it)


#: seconds between a pool worker's checks that its driver is still alive (where the parent-death
#: signal is not available, or missed it)
WATCH_S = 1.0


def _worker_init(driver_pid: int):
    """Initializer of every pool worker: the worker dies with its driver. On Linux the kernel
    sends it SIGKILL when the driver exits (``prctl(PR_SET_PDEATHSIG)``, even after ``kill -9``
    of the driver); a daemon thread also checks every ``WATCH_S`` that the driver is still its
    parent (other systems, and a driver that died before the signal was armed)."""
    import signal
    import sys
    import threading

    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1                         # linux/prctl.h
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):            # no libc prctl: the watcher alone
            pass
    if os.getppid() != driver_pid:                   # the driver died before the signal was armed
        os._exit(1)

    def watch():
        while True:
            time.sleep(WATCH_S)
            if os.getppid() != driver_pid:
                os._exit(1)

    threading.Thread(target=watch, name="driver-watch", daemon=True).start()


def _local_pool(raw, base, items, workers):
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn, not fork: the driver may hold torch / Open3D thread pools that do not survive a fork;
    # spawned workers inherit the environment, so single-threaded libraries are set here
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)                     # workers start on demand: keep it while the pool lives
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                                 initargs=(os.getpid(),)) as ex:
            pending = set()
            it = iter(items)
            for x in it:                                   # keep 2 x workers in flight
                pending.add(ex.submit(process_item, raw, base, x))
                if len(pending) >= 2 * workers:
                    break
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
                    nxt = next(it, None)
                    if nxt is not None:
                        pending.add(ex.submit(process_item, raw, base, nxt))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _ray(raw, base, items, workers, address=None):
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'goalgrasp-data[ray]'") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": dict(WORKER_ENV)})
        started = True
    try:
        task = ray.remote(num_cpus=1)(process_block)
        blocks = [items[i:i + RAY_BLOCK] for i in range(0, len(items), RAY_BLOCK)]
        refs = [task.remote(raw, base, b) for b in blocks]
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            for rec in ray.get(done[0]):
                yield rec
    finally:
        if started:
            ray.shutdown()


def build_dataset(p: Pipeline, out: str | Path, workers: int = 1, executor: str = "local",
                  limit: int | None = None, progress: bool = True, ray_address: str | None = None) -> BuildReport:
    """Build (or resume) the dataset of pipeline ``p`` in ``out``.

    workers : processes (local) or Ray CPUs; 1 with ``local`` runs in this process.
    limit : build at most this many of the missing scenes, then stop (rerun to continue).
    Returns a BuildReport; scenes that fail are recorded in the manifest and skipped.
    Raises ``ConfigError`` for bad arguments or an ``out`` built with other settings, and
    ``DatasetError`` when another process is writing ``out`` or writing fails (the scenes
    already written are kept).
    """
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor {executor!r}: use one of {EXECUTORS}")
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if limit is not None and limit < 0:
        raise ConfigError(f"--limit must be >= 0, got {limit}")
    t_start = time.perf_counter()
    created = not Path(out).exists()
    lock = lock_folder(out, "gg-data build-dataset")      # first: a second build refuses at once
    store = None
    try:
        items = scene_items(p)
        attrs, cats = _root_attrs(p)
        store = DatasetStore.open(out, p.identity(), attrs, cats, [it.scene_id for it in items],
                                  int(p.store["shard_mb"] * 1e6), p.store["compression"],
                                  p.store["image_compression"], lock=lock)
        report = _run(p, out, store, items, workers, executor, limit, progress, ray_address, t_start)
        if p.source["kind"] == "captures":              # folders that cannot be scenes: by name
            report.failed.update(capture_folders(p)[1])
        return report
    finally:
        if created and store is None:                  # stopped before it wrote a scene: leave no folder
            _remove_empty_build_folder(Path(out))
        lock.release()


def _remove_empty_build_folder(out: Path):
    """Remove what a build that stopped at once created in the new folder ``out``, while it still
    holds the folder's lock (so no other build can have taken it): its ``.lock``, empty
    ``shards/`` and ``staging/``, and the folder, each folder only if nothing else is there."""
    try:
        (out / LOCK).unlink(missing_ok=True)
        for d in (out / SHARDS, out / STAGING, out):
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
    except OSError:                                     # someone else's file appeared: leave it all
        pass


def _run(p, out, store, items, workers, executor, limit, progress, ray_address, t_start) -> BuildReport:
    from tqdm import tqdm

    todo_ids = set(store.todo())
    todo = [it for it in items if it.scene_id in todo_ids]
    report = BuildReport(Path(out), len(items), already=len(items) - len(todo), notes=list(store.notes))
    if limit is not None:
        todo = todo[:limit]
    raw, base = p.raw, str(p.base)
    if executor == "ray":
        results = _ray(raw, base, todo, workers, ray_address)
    elif workers > 1 and len(todo) > 1:
        results = _local_pool(raw, base, todo, min(workers, len(todo)))
    else:
        results = _serial(raw, base, todo)
    bar = tqdm(total=len(todo), desc=f"build {p.name}", unit="scene", disable=not progress or not todo)
    try:
        for rec in results:
            t0 = time.perf_counter()
            if isinstance(rec, Failure):
                store.fail(rec.scene_id, rec.index, rec.reason)
                report.failed[rec.scene_id] = rec.reason
            else:
                store.stage(rec)
                store.pack()
                report.built.append(rec.scene_id)
                if rec.scene_id in store.rebuilt:
                    report.rebuilt[rec.scene_id] = store.rebuilt[rec.scene_id]
                report.arrival_s.append(t0 - t_start)
                report.scene_timings.append(dict(rec.timings))
                for k, v in rec.timings.items():
                    report.timings[k] = report.timings.get(k, 0.0) + v
            report.write_s += time.perf_counter() - t0
            bar.update(1)
            bar.set_postfix(failed=len(report.failed))
        t0 = time.perf_counter()
        store.pack(final=True)
        report.write_s += time.perf_counter() - t0
    finally:
        bar.close()
    report.seconds = time.perf_counter() - t_start
    return report
