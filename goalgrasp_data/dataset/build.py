"""The per-scene work of ``gg-data build-dataset``: scene -> boxes -> grasps -> quality -> record.

``scene_items(pipeline)`` lists the work (synthetic indices or capture folders) in a fixed
order; ``process_item`` turns one item into a ``SceneRecord`` or a failure reason. It depends
only on the pipeline and the item, so any executor (serial, process pool, Ray) gives the same
records. Heavy state (catalogue, RCV model) is built once per process (``Worker``).
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from goalgrasp_data.synth.source import synth_config_of
from goalgrasp_data.dataset.pipeline import SPLITS, Pipeline, pipeline_from_dict
from goalgrasp_data.dataset.record import SceneRecord, scene_arrays
from goalgrasp_data.errors import GGDataError


@dataclass(frozen=True)
class Item:
    """One scene to build: ``index`` in the pipeline's list, ``scene_id``, and for captures the
    folder (relative to the pipeline's capture root)."""

    index: int
    scene_id: str
    folder: str | None = None


@dataclass
class Failure:
    scene_id: str
    index: int
    reason: str


def scene_items(p: Pipeline) -> list[Item]:
    """The pipeline's scenes in build order (synthetic: indices; captures: sorted folder names)."""
    from goalgrasp_data.synth.runner import scene_dir_name

    src = p.source
    if src["kind"] == "synth":
        return [Item(i, scene_dir_name(i)) for i in range(int(src["scenes"]))]
    folders, _ = capture_folders(p)
    return [Item(i, name, name) for i, name in enumerate(folders)]


def capture_folders(p: Pipeline) -> tuple[list[str], dict[str, str]]:
    """The capture folders of a captures pipeline, sorted: (names usable as scene ids, {printable
    name: why not} of the others). A scene id names a staged file, an HDF5 group and an export
    folder, so it must be one plain path component (``store.SCENE_ID``); a folder whose name is
    not (spaces, other scripts, bytes that are not UTF-8) is left out by name: rename it."""
    import os

    from goalgrasp_data.dataset.store import SCENE_ID_RULE, is_scene_id

    root = p.resolve(p.source["path"])
    names = sorted(d.name for d in root.iterdir() if d.is_dir() and not d.name.startswith("."))
    bad = {os.fsencode(n).decode("utf-8", "backslashreplace"): n for n in names if not is_scene_id(n)}
    why = {shown: (f"capture folder '{shown}': its name cannot be a scene id ({SCENE_ID_RULE}); rename the "
                   "folder and rerun") for shown in bad}
    return [n for n in names if is_scene_id(n)], why


#: ``splits.by``: what a split holds out. ``scene``: scenes (the default, and the only kind before);
#: ``template``: object templates (a category's mesh variant, ``gt_objects/template``);
#: ``category``: whole categories
SPLIT_BY = ("scene", "template", "category")
#: a scene holding objects of several splits goes to the most held-out one: no object of the test
#: split is ever seen in train or val, as a target or as clutter
_SPLIT_RANK = {"train": 0, "val": 1, "test": 2}


def key_split(seed: int, key: str, fractions: dict) -> str:
    """train / val / test of a template (``<category>#<variant>``) or a category from a hash of
    (dataset seed, key), like ``scene_split``: the same for every scene that holds it."""
    return scene_split(seed, key, fractions)


def held_out_split(seed: int, keys, fractions: dict) -> str:
    """The split of a scene whose objects have the template or category ``keys``: the most held
    out of theirs (test over val over train); train when there are none."""
    splits = [key_split(seed, k, fractions) for k in keys]
    return max(splits, key=_SPLIT_RANK.__getitem__, default="train")


def template_variant(category, mesh) -> int:
    """The template variant (``synth.templates``, 0 .. N_VARIANTS - 1) a synthetic object's mesh
    was scaled from: the one with the same faces whose vertices, times one scale, are the mesh's
    (``synth.compose``: vertices = template vertices x s, snapped); -1 when none matches."""
    from goalgrasp_data.synth.templates import N_VARIANTS, template

    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    for k in range(N_VARIANTS):
        tpl = template(category, k)
        tv, tf = np.asarray(tpl.mesh.vertices, np.float64), np.asarray(tpl.mesh.faces)
        if tv.shape != v.shape or tf.shape != f.shape or not np.array_equal(tf, f):
            continue
        s = float(np.einsum("ij,ij->", v, tv) / max(np.einsum("ij,ij->", tv, tv), 1e-30))
        if np.allclose(v, tv * s, rtol=0, atol=1e-6):
            return k
    return -1


def scene_split(seed: int, scene_id: str, fractions: dict) -> str:
    """train / val / test from a hash of (dataset seed, scene id): stable under resume, order and
    executor, and independent of which other scenes exist."""
    names = list(SPLITS)
    w = np.array([float(fractions[k]) for k in names])
    u = zlib.crc32(f"{seed}:{scene_id}".encode()) / 2**32
    return names[int(np.searchsorted(np.cumsum(w / w.sum()), u, side="right").clip(0, len(names) - 1))]


class Worker:
    """Per-process state for one pipeline: catalogue, grasp config, RCV model (lazily)."""

    def __init__(self, raw: dict, base: str):
        from goalgrasp_data.grasp.io import load_grasp_config
        from goalgrasp_data.synth.catalogue import load_catalogue

        self.p = pipeline_from_dict(raw, base)
        self.catalogue = load_catalogue(self.p.resolve(self.p.source.get("catalogue")))
        self.gripper, self.cfg = load_grasp_config(self.p.resolve(self.p.raw.get("grasp_config")))
        self.class_index = {n: i for i, n in enumerate(self.catalogue.names())}
        self.shape_of = {n: str(self.catalogue[n].shape_class) for n in self.catalogue.names()}
        self._model = None
        self._synth_cfg = None
        #: the pipeline's workspace (None: each scene's own; "none": no workspace)
        self.workspace = self.p.workspace()

    def relative(self, text: str) -> str:
        """A message with this machine's folders cut off (the manifest holds no absolute paths)."""
        roots = [self.p.base]
        if self.p.source["kind"] == "captures":
            roots.insert(0, self.p.resolve(self.p.source["path"]))
        for root in roots:
            text = text.replace(str(Path(root).resolve()) + "/", "").replace(str(root) + "/", "")
        return text

    @property
    def model(self):
        if self._model is None:
            from goalgrasp_data.rcv.detect import RCVModel

            self._model = RCVModel(self.p.resolve(self.p.raw.get("model")))
            self._model.use_catalogue(self.catalogue)
        return self._model

    def synth_config(self):
        if self._synth_cfg is None:
            self._synth_cfg = synth_config_of(self.p.source)
        return self._synth_cfg

    def load_scene(self, item: Item):
        """(Scene, meshes in the table frame as [(V, F)] in gt order, or None, scene seed)."""
        if self.p.source["kind"] == "synth":
            from goalgrasp_data.synth.compose import make_scene

            scene, meshes = make_scene(self.catalogue, self.synth_config(), self.p.seed, item.index)
            # the template each object was made from (the ground truth does not name it)
            self._templates = np.array([template_variant(self.catalogue[o.category], meshes[o.mesh])
                                        for o in scene.gt.objects], np.int16)
            # object-frame meshes and poses for the physics replay (sim_verify)
            self._sim_scene = ([(np.asarray(meshes[o.mesh].vertices), np.asarray(meshes[o.mesh].faces))
                                for o in scene.gt.objects], [o.table_from_obj for o in scene.gt.objects],
                               [o.category for o in scene.gt.objects])
            tab = []
            for o in scene.gt.objects:
                m, P = meshes[o.mesh], np.asarray(o.table_from_obj, float)
                tab.append((np.asarray(m.vertices) @ P[:3, :3].T + P[:3, 3], np.asarray(m.faces)))
            return scene, tab, int(np.random.SeedSequence([self.p.seed, item.index]).generate_state(1)[0])
        from goalgrasp_data.grasp.evaluate import load_scene_meshes
        from goalgrasp_data.scene.capture_io import read_capture

        folder = self.p.resolve(self.p.source["path"]) / item.folder
        scene = read_capture(folder)
        meshes = None
        if scene.gt is not None and all(o.mesh for o in scene.gt.objects):
            meshes = load_scene_meshes(folder, scene)
        return scene, meshes, -1

    def _boxes_file(self, item: Item):
        """The capture's boxes file for ``boxes: labels | file`` (``Pipeline.boxes_file_of``), else None."""
        if self.p.source["kind"] != "captures":
            return None
        return self.p.boxes_file_of(self.p.resolve(self.p.source["path"]) / item.folder)

    def process(self, item: Item) -> SceneRecord:
        """Build one scene's record. Raises ``GGDataError`` / ``ValueError`` for a bad scene."""
        from goalgrasp_data.grasp.scene import scene_grasps
        from goalgrasp_data.grasp.sources import MODEL_SOURCES
        from goalgrasp_data.grasp.workspace import grasps_in_workspace, objects_in_workspace
        from goalgrasp_data.scene.workspace import resolve_workspace
        from goalgrasp_data.synth.templates import template_seconds

        t = {}
        self._templates = None
        t0 = time.perf_counter()
        tpl0 = template_seconds()
        scene, meshes, scene_seed = self.load_scene(item)
        t["scene_s"] = time.perf_counter() - t0
        t["templates_s"] = template_seconds() - tpl0            # part of scene_s: templates built or loaded
        t0 = time.perf_counter()
        src = self.p.boxes
        ws = resolve_workspace(scene, None, self.workspace)       # the pipeline's, else the scene's own
        objects, T, skipped = objects_in_workspace(scene, ws, src, self.model if src in MODEL_SOURCES else None,
                                                   self._boxes_file(item), self.catalogue.names())
        scene = _with_table(scene, T)
        t["boxes_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        gseed = zlib.crc32(f"{self.p.seed}:{item.scene_id}".encode())
        from goalgrasp_data.grasp.observed import observation_from_scene

        obs = observation_from_scene(scene, T) if self.cfg.observed_filters else None
        res = scene_grasps(objects, T, self.catalogue, self.gripper, self.cfg, seed=gseed, observation=obs)
        res, n_out = grasps_in_workspace(res, ws, T, scene.camera.K)
        if self.p.raw.get("hard_negatives") is not None:      # perturbed copies of accepted grasps
            from goalgrasp_data.grasp.perturb import PerturbConfig, with_perturbations

            res = with_perturbations(res, objects, T, self.gripper, self.cfg, obs,
                                     PerturbConfig.from_dict(self.p.raw["hard_negatives"]), gseed)
        keep = None if self.p.store["rejected"] else res.grasps.extra["filter_bits"] == 0
        t["grasps_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        quality = gt_M = None
        store_gt = self.p.store["gt_boxes"] and scene.gt is not None
        if self.p.store["quality"] and meshes is not None and scene.gt is not None:
            quality, gt_M = self._quality(res, scene, T, meshes)
        t["quality_s"] = time.perf_counter() - t0
        arrays = scene_arrays(scene, res.objects, res, self.class_index, self.shape_of, quality, gt_M,
                              self.p.store["images"], store_gt, keep)
        gt = scene.gt
        if store_gt and self._templates is not None and "gt_objects/object_id" in arrays:
            arrays["gt_objects/template"] = self._templates
        novel = set(self.p.splits["novel_categories"])
        cats = {o.category for o in res.objects} | ({o.category for o in gt.objects} if gt else set())
        split = "novel" if cats & novel else self._split(item, res, gt)
        attrs = {"scene_id": item.scene_id, "index": item.index,
                 "source": "synth" if self.p.source["kind"] == "synth" else "capture",
                 "seed": scene_seed, "mix": (gt.mix or "") if gt else "", "box_source": src, "split": split,
                 "target_id": int(gt.target_id) if gt is not None and gt.target_id is not None else -1,
                 "skipped_detections": "; ".join(f"{k}: {v}" for k, v in sorted(skipped.items())),
                 "workspace": "" if ws is None else json.dumps(dict(ws.to_record(), grasps_removed=n_out),
                                                               sort_keys=True)}
        if self.p.raw.get("sim_verify") is not None and self.p.source["kind"] == "synth":
            t0 = time.perf_counter()
            arrays["grasps/sim/outcome"] = self._sim_verify(arrays)
            t["sim_s"] = time.perf_counter() - t0
        from goalgrasp_data.dataset.record import check_arrays

        problems = check_arrays(arrays, item.scene_id, self.gripper.stroke_m)
        if problems:                                   # never store a scene that breaks the layout
            raise GGDataError("record breaks the dataset layout: " + "; ".join(problems[:3]))
        return SceneRecord(item.scene_id, item.index, attrs, arrays, t)

    def _split(self, item: Item, res, gt) -> str:
        """The scene's split by ``splits.by`` (``SPLIT_BY``): its id's hash, or the most held-out
        split of its objects' templates (ground-truth objects of a synthetic scene; a scene
        without them falls back to its categories) or categories (detected and ground truth)."""
        by = self.p.splits.get("by", "scene")
        fr = self.p.splits["fractions"]
        if by == "scene":
            return scene_split(self.p.seed, item.scene_id, fr)
        if by == "template" and gt is not None and self._templates is not None:
            keys = {f"{o.category}#{int(v)}" for o, v in zip(gt.objects, self._templates, strict=True)}
        else:
            keys = {o.category for o in res.objects} | ({o.category for o in gt.objects} if gt else set())
        return held_out_split(self.p.seed, sorted(keys), fr)

    def _quality(self, res, scene, T, meshes):
        """Analytic quality of every candidate on the true meshes (table frame, metres; ``T`` is
        ``table_from_cam``), for grasps of objects matched to a ground-truth box; unmatched
        objects' grasps fail with M = 0."""
        from goalgrasp_data.dataset.record import match_to_gt
        from goalgrasp_data.geometry.transforms import invert_rigid
        from goalgrasp_data.grasp.quality import GRADED_MUS, analytic_quality
        from goalgrasp_data.grasp.scene import stability

        g = res.grasps
        n = len(g)
        gi = match_to_gt([o.box_table for o in res.objects], [o.box_table for o in scene.gt.objects])
        per = np.repeat(gi, np.diff(res.offsets)) if n else np.zeros(0, np.int32)
        ok = per >= 0
        nan3 = np.full((n, 3), np.nan)
        q = {"success_mu04": np.zeros(n, bool), "min_mu": np.full(n, np.inf), "collision": np.zeros(n, bool),
             "contact_both": np.zeros(n, bool), "contact_left": nan3, "contact_right": nan3.copy(),
             "normal_left": nan3.copy(), "normal_right": nan3.copy()}
        M = np.zeros(n)
        if ok.any():
            sel = np.flatnonzero(ok)
            gt_ = g.select(sel).transformed(T, "table")
            # the graded label: the smallest mu of GraspNet-1Billion's grid 0.1..1.0 at which it holds
            qq = analytic_quality(gt_.poses, gt_.width, gt_.depth, per[sel], meshes, self.gripper, table_z=0.0,
                                  mus=GRADED_MUS)
            for k in q:
                q[k][sel] = qq[k]
            cam_from_table = invert_rigid(T)
            for j in np.unique(per[sel]):                      # per object, not per grasp
                s = sel[per[sel] == j]
                M[s] = stability(g.select(s), scene.gt.objects[j].box_table.transformed(cam_from_table),
                                 self.cfg.alpha)[0]
        return q, M


    def _sim_verify(self, a: dict) -> np.ndarray:
        """Physics-verified labels: replay the ``sim_verify.top_k`` best accepted grasps of each
        object matched to a ground-truth object (``physics.sim``, its stated model) and return the
        outcome per stored grasp (int8: -1 not replayed, else an index into ``sim.OUTCOMES``)."""
        from goalgrasp_data.physics.sim import OUTCOMES, GraspSim, hand_pose

        k = int((self.p.raw["sim_verify"] or {}).get("top_k", 5))
        n = len(a["grasps/score"])
        out = np.full(n, -1, np.int8)
        off, fb, score, gi = a["objects/grasp_offsets"], a["grasps/filter_bits"], a["grasps/score"], a["objects/gt_index"]
        sel, tgt = [], []
        for j in range(len(off) - 1):                  # per object: its best accepted grasps
            if gi[j] < 0:
                continue
            idx = np.arange(off[j], off[j + 1])
            idx = idx[fb[idx] == 0]
            idx = idx[np.argsort(-score[idx], kind="stable")][:k]
            sel.extend(idx.tolist())
            tgt.extend([int(gi[j])] * len(idx))
        if not sel:
            return out
        meshes, poses, cats = self._sim_scene
        sim = GraspSim(meshes, poses, self.gripper, densities=[self.catalogue[c].density_kg_m3() for c in cats])
        T = a["camera/table_from_cam"]
        for i, j in zip(sel, tgt, strict=True):        # one physics episode per grasp
            r = sim.run(hand_pose(T, a["grasps/pose"][i], a["grasps/depth"][i]), float(a["grasps/width"][i]), j)
            out[i] = OUTCOMES.index(r["outcome"])
        return out


def _with_table(scene, T):
    from dataclasses import replace

    if scene.camera.table_from_cam is not None:
        return scene
    return replace(scene, camera=scene.camera.with_table(T))


_WORKERS: dict[str, Worker] = {}


def _key(raw: dict, base: str) -> str:
    import json

    # a folder's name may hold any bytes (surrogate-escaped by os.fsdecode): hashed as those bytes
    return hashlib.sha256((json.dumps(raw, sort_keys=True) + "|" + base).encode("utf-8", "surrogateescape")).hexdigest()


def init_process(threads: int = 1):
    """Settings for a build process: one torch thread (same results in every executor)."""
    import os

    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:                                # pragma: no cover - torch is a dependency
        pass


def process_item(raw: dict, base: str, item: Item) -> SceneRecord | Failure:
    """Build one item in this process (the worker state is cached per pipeline). A bad scene
    returns a ``Failure`` with its reason instead of raising, so the batch goes on."""
    key = _key(raw, base)
    if key not in _WORKERS:
        init_process()
        _WORKERS[key] = Worker(raw, base)
    w = _WORKERS[key]
    try:
        return w.process(item)
    except GGDataError as e:
        return Failure(item.scene_id, item.index, w.relative(str(e)))
    except Exception as e:                 # a scene we cannot handle must not stop the batch
        return Failure(item.scene_id, item.index, w.relative(f"unexpected {type(e).__name__}: {e}"))


def process_block(raw: dict, base: str, items: list[Item]) -> list[SceneRecord | Failure]:
    """A block of items (one Ray task)."""
    return [process_item(raw, base, it) for it in items]
