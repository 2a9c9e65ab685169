"""``gg-data rcv detect``: recursive cross-view inference with a trained model folder.

1. The front detector finds each object's class, confidence and amodal 2D box in the RGB image
   (its per-class boxes grouped into one per object, ``group_front``); the crop classifier, when
   the model has one, gives each box's class probabilities from a crop of the RGB image.
2. Each box's frustum points (table frame, table removed) are rendered into top and side views;
   the top detector gives the footprint and yaw (oriented box), the side detector the height;
   ``lift_box`` turns them into a yaw-only 3D box.
3. The next level keeps the points inside that box (grown by ``GROW_M``) and renders views
   centred on it; repeat until the box changes less than ``iou_stop`` or ``max_levels``.
All crops of a level go to the detectors in one batched call per view.
4. A second pass (ours) lifts boxes around the above-table points that no lifted box holds
   (``point_proposals``: connected blobs of those pixels), for one level, with a confidence below
   the front detector's, so objects the front detector missed (thin, or mostly hidden) are found.
Lifted boxes that overlap a more confident one (3D IoU > 0.25) are the same object and lose their
box (``suppress_duplicates``); so do, on the final boxes, those whose points lie inside more
confident boxes (``suppress_explained``).
5. Amodal completion (ours, ``complete_hidden``): a box short of its class's mean size grows
   towards it on a face the camera cannot see past (the slab behind a nearer surface), so a
   partly hidden object's box reaches behind its occluder. Before it, a box floating over hidden
   space reaches down to the table (``ground_hidden_bottoms``: the side view saw only what stood
   above a nearer object).
Outputs per object: Box3D in the table frame and in the camera frame,
class (the one with the most confidence summed over the front view, the crop classifier and every
level's top and side views, weighed by how the box's size fits each class), confidence
(the front detection's), the points inside the final box (the paper's ``obj_pcs``), levels run, and why it
stopped. Objects that cannot be lifted are reported with their reason, never silently dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.geometry.box3d import Box3D, box_iou_3d, points_in_boxes
from goalgrasp_data.geometry.transforms import invert_rigid
from goalgrasp_data.rcv.crossview import lift_box, lift_boxes
from goalgrasp_data.rcv.labels import TABLE_SNAP_M, frustum_points, level_views
from goalgrasp_data.rcv.yolo_env import VIEWS

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "rcv_default"
#: recursion levels. Measured on 16 held-out scenes (seed 999, shipped model): mean best IoU
#: 0.326 / 0.346 / 0.344 / 0.339 after 1 / 2 / 3 / 4 levels at 0.49 / 0.52 / 0.72 / 0.87 s per
#: scene, so levels past 2 cost time and buy nothing (docs/rcv.md)
MAX_LEVELS = 2


@dataclass
class Detection:
    """One RCV object. box_table : yaw-only Box3D, table frame, metres. category, confidence.
    points_table : (n, 3) the frustum points inside the box. front_box : [u0, v0, u1, v1] px.
    levels : recursion levels run. stop : "converged" | "max_levels" | a failure reason
    (then box_table is None). source : "front" (the front detector's box), "points" (a box
    around points no front detection explained, ``point_proposals``, lifted by the cross views)
    or "blob" (a box fitted to such points that no network box explains, class
    ``unknown:<shape_class>``, ``rcv.passes.unknown``). votes : (n_classes,) the class votes
    summed over the views (``class_scores``' input), or None. support : the share of what the
    camera sees through the box that is its object (``rcv.passes.trust``), or None."""

    category: str
    confidence: float
    front_box: np.ndarray
    box_table: Box3D | None = None
    points_table: np.ndarray | None = None
    levels: int = 0
    stop: str = ""
    view_conf: dict = field(default_factory=dict)
    source: str = "front"
    votes: np.ndarray | None = None
    support: float | None = None


class RCVModel:
    """A model folder: ``manifest.json``, ``{front,top,side}.npz`` and optionally ``classify.npz``
    (tensors only, ``rcv.weights``; a folder of pickled ``.pt`` checkpoints is refused), loaded lazily."""

    def __init__(self, model_dir: str | Path | None = None):
        from goalgrasp_data.config_io import load_json_file
        from goalgrasp_data.rcv.yolo_env import ALL_VIEWS
        from goalgrasp_data.rcv.weights import check_folder, verify_weights, weights_file

        self.dir = Path(model_dir) if model_dir else DEFAULT_MODEL
        man = self.dir / "manifest.json"
        if not man.is_file():
            raise ConfigError(f"{self.dir}: not an RCV model folder (no manifest.json); train one with `gg-data rcv train`")
        self.manifest = load_json_file(man)
        if not isinstance(self.manifest, dict) or not isinstance(self.manifest.get("views", []), list) \
                or not isinstance(self.manifest.get("classes"), list):
            raise ConfigError(f"{man}: needs 'views' and 'classes' lists; is this a model manifest?")
        listed = self.manifest.get("views", [])
        missing = [v for v in VIEWS if v not in listed]
        if missing:
            raise ConfigError(f"{self.dir}: the model lacks the {missing} view(s); it needs {list(VIEWS)}")
        self.views = [v for v in ALL_VIEWS if v in listed]
        check_folder(self.dir, self.manifest, self.views)     # refuses pickled (legacy) weights, reads none
        absent = [v for v in self.views if not (self.dir / weights_file(v)).is_file()]
        if "classify" in absent:
            raise ConfigError(f"{self.dir}: the manifest lists the crop classifier but {weights_file('classify')} is "
                              "missing; copy it back, or remove \"classify\" from the manifest's views to run without it")
        if absent:
            raise ConfigError(f"{self.dir}: the model lacks the {absent} view(s) ({[weights_file(v) for v in absent]} "
                              f"missing); it needs {list(VIEWS)}")
        verify_weights(self.dir, self.manifest, self.views)   # numeric arrays only, hashes as recorded
        self.classes = list(self.manifest["classes"])
        #: the front-view confidence threshold the model was validated with (manifest "detect_conf")
        self.detect_conf = float(self.manifest.get("detect_conf", 0.25))
        #: per-class box size statistics of the training labels (``rcv.labels.size_prior``), or {}
        self.size_prior = dict(self.manifest.get("size_prior", {}))
        self.size_prior_source = {c: "labels" for c in self.size_prior}
        self._take_shapes(_default_catalogue())
        self._models = {}

    def _take_shapes(self, catalogue) -> None:
        """The box fits each class gets, from ``catalogue`` (the default one until
        ``use_catalogue`` gives the one in use; None: no fits)."""
        #: per class, the round body its box is fitted to (``round_kind``); a class without one
        #: is not fitted
        self.round_kinds = _round_kinds(self.classes, catalogue)
        #: the classes of shape class box, whose boxes turn to their top points' rectangle
        #: (``geometry.box_fit.fit_footprint``)
        self.footprint_classes = _shape_classes(self.classes, catalogue, "box")
        #: the classes of shape class tool (pens, screws), whose boxes lying on the table turn to
        #: the line their points show (``geometry.box_fit.fit_bar``)
        self.bar_classes = _shape_classes(self.classes, catalogue, "tool")

    def check_classes(self, catalogue_names: list[str], catalogue_path=None) -> None:
        """Refuse a catalogue that lacks some of the model's classes (a model folder without a
        ``catalogue`` record; ``use_catalogue`` checks the record where there is one)."""
        unknown = [c for c in self.classes if c not in catalogue_names]
        if unknown:
            cat = catalogue_path or "pipelines/categories.yaml"
            raise ConfigError(f"{self.dir}: model classes {unknown} are not in the catalogue {cat}; "
                              f"add them to {cat}, pass the catalogue the model was trained with (--catalogue), "
                              "or retrain")

    def use_catalogue(self, catalogue) -> None:
        """Check the model against ``catalogue`` (a ``synth.catalogue.Catalogue``) and take its
        size ranges. A model folder whose manifest records the catalogue it was trained with
        (``catalogue``: ``Catalogue.record()``) is refused (``ConfigError`` naming the folder, the
        file and every difference) unless the record is the same; one without a record only needs
        its classes in the catalogue (``check_classes``). Classes are matched by name. Then the
        catalogue's ``box_size_m`` ranges (``Catalogue.size_prior``) replace the training labels'
        ``size_prior`` of those classes; the other classes keep the labels' prior."""
        rec = self.manifest.get("catalogue")
        if rec is None:
            self.check_classes(catalogue.names(), catalogue.path)
        else:
            diff = catalogue_difference(rec, catalogue.record())
            if diff:
                raise ConfigError(
                    f"{self.dir}: the model was trained with another catalogue than {catalogue.path or 'the one given'} "
                    f"({'; '.join(diff)}); pass the catalogue it was trained with (--catalogue FILE), or retrain "
                    f"the model on this one (gg-data rcv train --catalogue {catalogue.path or 'FILE'})")
        ranges = {c: p for c, p in catalogue.size_prior().items() if c in self.classes}
        self.size_prior = {**dict(self.manifest.get("size_prior", {})), **ranges}
        #: per class with a prior, where it comes from: "catalogue" (box_size_m) or "labels"
        self.size_prior_source = {c: ("catalogue" if c in ranges else "labels") for c in self.size_prior}
        self._take_shapes(catalogue)

    def _model(self, view: str):
        if view not in self._models:
            from goalgrasp_data.rcv.weights import load_yolo

            from goalgrasp_data.rcv.runtime import use_onnx

            y = load_yolo(self.dir, view, self.manifest["weights"][view])
            use_onnx(y.model, view, self.manifest["weights"][view])   # the forward on ONNX Runtime (rcv.runtime)
            self._models[view] = y
        return self._models[view]

    @property
    def has_classifier(self) -> bool:
        """Whether the model folder has the crop classifier (``classify.npz``, optional)."""
        return "classify" in self.views

    def classify(self, rgb: np.ndarray, boxes: np.ndarray, timings: dict | None = None) -> np.ndarray | None:
        """Class probabilities ``(k, n_classes)``, in the model's class order, of the front boxes
        ``boxes`` (k, 4) xyxy pixels of ``rgb``, from the crop classifier in one batched call
        (``rcv.labels.square_crop``); None when the model has no classifier. A class the
        classifier was not trained on gets probability 0."""
        import time

        from goalgrasp_data.rcv.labels import square_crop

        if not self.has_classifier or len(boxes) == 0:
            return None
        size = int(self.manifest["imgsz"]["classify"])
        crops = [square_crop(rgb, b, size)[..., ::-1] for b in boxes]     # ultralytics takes BGR
        t0 = time.perf_counter()
        res = self._model("classify").predict(crops, imgsz=size, verbose=False, device="cpu")
        if timings is not None:
            timings["yolo_s"] = timings.get("yolo_s", 0.0) + time.perf_counter() - t0
        names = res[0].names
        unknown = [n for n in names.values() if n not in self.classes]
        if unknown:
            raise ConfigError(f"{self.dir / 'classify.npz'}: classifier classes {unknown} are not the model's "
                              f"{self.classes}; retrain it on this model's label set")
        probs = np.zeros((len(res), len(self.classes)))
        cols = [self.classes.index(n) for _, n in sorted(names.items())]
        probs[:, cols] = np.stack([r.probs.data.cpu().numpy() for r in res])
        return probs

    def predict(self, view: str, images_rgb: list[np.ndarray], conf: float, timings: dict | None = None):
        """Batched YOLO call: per image ``(boxes, cls, conf)``; boxes ``(k, 4)`` xyxy or, in the top
        view, ``(k, 5)`` [cu, cv, w, h, angle] (pixels, radians)."""
        import time

        if not images_rgb:
            return []
        t0 = time.perf_counter()
        res = self._model(view).predict([im[..., ::-1] for im in images_rgb], imgsz=self.manifest["imgsz"][view],
                                        conf=conf, verbose=False, device="cpu")
        if timings is not None:
            timings["yolo_s"] = timings.get("yolo_s", 0.0) + time.perf_counter() - t0
        out = []
        for r in res:
            b = r.obb if view == "top" else r.boxes
            if b is None or len(b) == 0:
                out.append((np.zeros((0, 5 if view == "top" else 4)), np.zeros(0, int), np.zeros(0)))
                continue
            xy = (b.xywhr if view == "top" else b.xyxy).cpu().numpy().astype(np.float64)
            out.append((xy, b.cls.cpu().numpy().astype(int), b.conf.cpu().numpy().astype(np.float64)))
        return out


#: class vote (measured on 60 held-out scenes, seed 998, objects >= 90 % visible, mean IoU /
#: AP@0.25; docs/rcv.md): the best class per view only 0.645 / 0.806; every class each view
#: offers for the object (``group_front``, ``view_votes``) 0.656 / 0.825; plus a floor so the size
#: prior can pick a class no view offered 0.660 / 0.837; plus the crop classifier at weight 1:
#: 0.664 / 0.842, 3: 0.667 / 0.851, 6: 0.663 / 0.844
CLS_WEIGHT = 3.0
#: vote every class gets, so a box whose size fits only a class no view named can still take it
VOTE_FLOOR = 0.05
#: front boxes overlapping a more confident one by more than this 2D IoU are the same object
#: (ultralytics' own NMS threshold); their classes join its vote
FRONT_GROUP_IOU = 0.7


#: weight of the size prior's log likelihood against the log of the summed votes. Measured with
#: ``pick_pair`` (seed 998 / 999 / 997, objects >= 90 % visible, IoU / AP@0.25): 1: 0.716 / 0.930,
#: 0.676 / 0.914, 0.773 / 0.961; 0.7: 0.716 / 0.930, 0.693 / 0.936, 0.773 / 0.961; 0.5: 0.715 /
#: 0.928, 0.693 / 0.939, 0.773 / 0.963 (half hidden on seed 998: 0.361 -> 0.418). Once the crop
#: classifier joined the vote, the full prior overruled it too often (a slightly thick pen's box
#: reads as a screw's)
SIZE_WEIGHT = 0.5


def class_scores(votes: np.ndarray, size: np.ndarray | None, prior: dict, classes: list[str]) -> np.ndarray:
    """Log score per class (len(classes),) of one object: the log of its summed view votes plus
    ``VOTE_FLOOR``, plus ``SIZE_WEIGHT`` times how its box size ``size`` (3,) metres fits each
    class's training sizes (``size_log_likelihood``; skipped without a box or a prior)."""
    score = np.log(np.asarray(votes, float) + VOTE_FLOOR)
    if size is not None and prior:
        score = score + SIZE_WEIGHT * size_log_likelihood(size, prior, classes)
    return score


def voted_class(model: "RCVModel", votes: np.ndarray, size: np.ndarray | None, prior: dict | None = None) -> str:
    """The class name ``class_scores`` ranks first for ``votes`` and a box of ``size`` (3,)
    metres, with ``model``'s size prior (or ``prior``)."""
    prior = model.size_prior if prior is None else prior
    return model.classes[int(np.argmax(class_scores(votes, size, prior, model.classes)))]


def class_mean_sorted(model: "RCVModel", category: str) -> np.ndarray:
    """The mean box size (3,) metres of ``category`` in ``model``'s size prior, large to small."""
    return np.sort(np.exp(np.asarray(model.size_prior[category]["log_mean"], float)))[::-1]


def iou_xyxy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """2D IoU (n, m) of axis-aligned boxes ``a`` (n, 4) and ``b`` (m, 4), xyxy pixels."""
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None] - inter, 1e-12)


def group_front(pred, n_classes: int, iou_thr: float = FRONT_GROUP_IOU):
    """One front box per object from the detector's per-class boxes (class-agnostic NMS that
    keeps what it suppresses): ``(boxes (k, 4), cls (k,), conf (k,), votes (k, n_classes))``,
    where ``votes[i, c]`` is the best confidence any box of class c overlapping box i gave. A
    weak classifier returns one object once per class it hesitates between; those become votes.
    Pixels."""
    xy, cl, cf = pred
    order = np.argsort(-cf, kind="stable")
    xy, cl, cf = xy[order], cl[order], cf[order]
    iou = iou_xyxy(xy, xy)
    keep: list[int] = []
    owner = np.full(len(cf), -1)
    for i in range(len(cf)):                       # greedy NMS over the (few) front boxes
        over = [a for a, j in enumerate(keep) if iou[i, j] > iou_thr]
        if over:
            owner[i] = over[0]
        else:
            owner[i] = len(keep)
            keep.append(i)
    votes = np.zeros((len(keep), n_classes))
    np.maximum.at(votes, (owner, cl), cf)
    k = np.array(keep, int)
    return xy[k], cl[k], cf[k], votes


def view_votes(pred, best: np.ndarray | None, n_classes: int, obb: bool) -> np.ndarray:
    """Class votes (n_classes,) of one cross view: per class, the best confidence of the boxes
    on the same object as the view's best box ``best`` (side: 2D IoU >= 0.5; top, oriented
    boxes [cu, cv, w, h, angle]: centre within 0.3 of its shorter side). Pixels."""
    v = np.zeros(n_classes)
    if best is None:
        return v
    boxes, cls, conf = pred
    if obb:
        near = np.linalg.norm(boxes[:, :2] - best[:2], axis=1) <= 0.3 * min(best[2], best[3])
    else:
        near = iou_xyxy(boxes, best[None])[:, 0] >= 0.5
    np.maximum.at(v, cls[near], conf[near])
    return v


def _best(pred):
    """The most confident box of a view: ``(box, class, confidence)`` or ``(None, -1, 0)``."""
    boxes, cls, conf = pred
    if len(conf) == 0:
        return None, -1, 0.0
    i = int(np.argmax(conf))
    return boxes[i], int(cls[i]), float(conf[i])


#: cross-view detections (top, side) at least this confident are candidates
CROSS_CONF = 0.01
#: candidates per cross view tried in ``pick_pair`` (the most confident)
PAIR_TOPK = 5
#: exponent of the 2D IoU in ``pick_pair``'s score
PAIR_IOU_POWER = 6.0


def pick_pair(top_pred, side_pred, top_view, side_view, box2d: np.ndarray, camera,
              cam_from_table: np.ndarray) -> tuple[int, int]:
    """The (top, side) detection pair of one crop whose lifted 3D box agrees best with the
    front box ``box2d`` [u0, v0, u1, v1] pixels: each of the ``PAIR_TOPK`` most confident top
    boxes [cu, cv, w, h, angle] and side boxes [u0, v0, u1, v1] (view pixels) is lifted
    (``lift_boxes``, table frame, metres), projected into the camera image (``camera.K``,
    ``cam_from_table`` (4, 4), metres; ``rcv.labels.front_boxes``), and the pair with the largest
    ``conf_top * conf_side * IoU_2d ** PAIR_IOU_POWER`` wins. A frustum holds every object behind
    or in front of the target, and the most confident cross-view box is often one of those; the
    front box says which object the crop is about. Indices into the predictions, or (-1, -1)
    when a view has none. Vectorised over the pairs."""
    from goalgrasp_data.geometry.transforms import rot_z
    from goalgrasp_data.rcv.labels import front_boxes

    tb, _, tc = top_pred
    sb, _, sc = side_pred
    if len(tc) == 0 or len(sc) == 0:
        return -1, -1
    ti = np.argsort(-tc, kind="stable")[:PAIR_TOPK]
    si = np.argsort(-sc, kind="stable")[:PAIR_TOPK]
    a, b = np.repeat(ti, len(si)), np.tile(si, len(ti))
    c, sz, yaw = lift_boxes(tb[a], sb[b], top_view, side_view, table_snap_m=TABLE_SNAP_M)
    fb = front_boxes(c, np.maximum(sz, 1e-4), rot_z(yaw).reshape(-1, 3, 3), camera, cam_from_table)
    ok = np.isfinite(fb).all(1)
    iou = np.zeros(len(a))
    if ok.any():
        iou[ok] = iou_xyxy(fb[ok], np.asarray(box2d, float)[None])[:, 0]
    score = tc[a] * sc[b] * iou ** PAIR_IOU_POWER
    k = int(np.argmax(score)) if score.max() > 0 else 0      # no overlap at all: the most confident pair
    return int(a[k]), int(b[k])


#: spread (log size) added to each class's own when a lifted box's size is compared with it.
#: Tuned on 60 held-out scenes of seed 998 (objects >= 90 % visible, mean IoU / AP@0.25):
#: no prior 0.556 / 0.676; 0.08: 0.606 / 0.770; 0.11: 0.604 / 0.758; 0.15: 0.604 / 0.758;
#: 0.25: 0.588 / 0.730; 0.4: 0.588 / 0.729 (docs/rcv.md)
SIZE_SIGMA = 0.1


#: absolute error (metres) of a lifted box's sides, added to the size prior's spread in log
#: units relative to each class's mean size: the cross views are rendered at 2 mm per pixel and
#: their boxes are a few pixels off, which is a large share of a pen's 12 mm but not of a box's
#: 200 mm. Measured on 60 held-out scenes of seed 998 (objects >= 90 % visible, IoU / AP@0.25,
#: with ``pick_pair``): 0 mm 0.720 / 0.922; 5 mm 0.724 / 0.935
SIZE_ABS_M = 0.005
def catalogue_difference(trained: dict, given: dict) -> list[str]:
    """What differs between the catalogue record a model was trained with (``trained``, its
    manifest's ``catalogue``) and ``given`` (``Catalogue.record()``): classes only in one, and
    classes whose shape class changed. [] = the same. A malformed record is one difference."""
    if not isinstance(trained, dict) or not isinstance(trained.get("classes"), list):
        return ["its manifest's 'catalogue' record has no 'classes' list"]
    a, b = set(trained["classes"]), set(given["classes"])
    out = []
    if a - b:
        out.append(f"classes {sorted(a - b)} are missing from the catalogue")
    if b - a:
        out.append(f"classes {sorted(b - a)} are not in the model")
    sa, sb = trained.get("shape_classes") or {}, given["shape_classes"]
    changed = [f"{c}: {sa[c]} -> {sb[c]}" for c in sorted(a & b) if c in sa and sa[c] != sb[c]]
    if changed:
        out.append(f"shape classes differ ({', '.join(changed)})")
    return out


#: the spread of sides shorter than the class's mean is this many times wider: a box lifted from
#: partly hidden points falls short of the object more often than it overshoots it. Measured
#: (seed 998 / 999 / 997, IoU / AP@0.25 of objects >= 90 % visible; half hidden): 1: 0.715 / 0.928,
#: 0.693 / 0.939, 0.773 / 0.963; 0.325 / 0.418, 0.474 / 0.600, 0.494 / 0.668. 1.5: 0.717 / 0.939,
#: 0.693 / 0.932, 0.764 / 0.949; 0.356 / 0.471, 0.572 / 0.760, 0.501 / 0.719. 2: 0.712 / 0.939,
#: 0.680 / 0.922, 0.762 / 0.889; 0.410 / 0.615, 0.606 / 0.827, 0.501 / 0.705
SIZE_SHORT_FACTOR = 1.5


def size_log_likelihood(size: np.ndarray, prior: dict, classes: list[str]) -> np.ndarray:
    """How well a box of ``size`` (3,) metres fits each class's training sizes (``prior``, see
    ``rcv.labels.size_prior``): the log of a Gaussian on the log of the sizes sorted large to
    small, with the class's spread widened by ``SIZE_SIGMA`` and by ``SIZE_ABS_M`` relative to its
    mean size, and by ``SIZE_SHORT_FACTOR`` for sides shorter than the mean. (len(classes),); 0 for a class without a prior. Vectorised over classes."""
    L = np.log(np.sort(np.maximum(np.asarray(size, float), 1e-4))[::-1])
    has = np.array([c in prior for c in classes])
    mu = np.array([prior[c]["log_mean"] if c in prior else [0.0] * 3 for c in classes])
    sd = np.array([prior[c]["log_std"] if c in prior else [0.0] * 3 for c in classes])
    var = sd ** 2 + SIZE_SIGMA ** 2 + (SIZE_ABS_M / np.exp(mu)) ** 2
    var = np.where(L[None] < mu, var * SIZE_SHORT_FACTOR ** 2, var)
    ll = -0.5 * np.sum((L[None] - mu) ** 2 / var, axis=1)
    return np.where(has, ll, 0.0)


#: refinement by the object's points (measured on 60 held-out scenes, seed 998: mean IoU of
#: objects >= 90 % visible 0.540 -> 0.556; on the 30 of docs/rcv.md 0.493 -> 0.516).
#: Footprints at least this elongated take the points' yaw
REFINE_ELONGATED = 1.4
#: points within this of the detected box are the object's
REFINE_MARGIN_M = 0.01
#: a face whose points reach within this of it is seen: it moves half-way to the points
REFINE_SEEN_M = 0.02


def refine_with_points(box: Box3D, points_table: np.ndarray) -> Box3D:
    """The lifted box corrected by the frustum points it holds (table frame, metres; docs/rcv.md).

    1. Yaw: an elongated footprint (ratio >= ``REFINE_ELONGATED``) turns to the principal axis of
       its points' footprint, taken as the symmetric direction nearest the detected yaw.
    2. Extents: along each box axis, a face whose points come within ``REFINE_SEEN_M`` of it
       (or pass it) is seen, and moves half-way to the points' extent (1st / 99th percentile). A
       face the points stop short of is hidden, and the detector's amodal extent stands. The
       bottom stays on the table when it was there.
    Fewer than 20 points leave the box as it is."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box

    P = np.asarray(points_table, dtype=np.float64).reshape(-1, 3)
    inside = points_in_boxes(P, [box.center], [box.size], [box.R], margin=REFINE_MARGIN_M)[:, 0]
    if inside.sum() < 20:
        return box
    yaw = box.yaw
    if box.size[0] >= REFINE_ELONGATED * box.size[1]:
        q = P[inside, :2] - P[inside, :2].mean(0)
        ax = np.linalg.eigh(q.T @ q)[1][:, -1]
        cand = np.arctan2(ax[1], ax[0]) + np.arange(4) * np.pi / 2
        d = (cand - yaw + np.pi) % (2 * np.pi) - np.pi
        box = canonical_yaw_box(box.center, box.size[:2], box.size[2], yaw + d[np.argmin(np.abs(d))])
        inside = points_in_boxes(P, [box.center], [box.size], [box.R], margin=REFINE_MARGIN_M)[:, 0]
        if inside.sum() < 20:
            return box
    loc = (P[inside] - box.center) @ box.R
    lo_p, hi_p = np.percentile(loc, 1, axis=0), np.percentile(loc, 99, axis=0)
    lo_d, hi_d = -0.5 * box.size, 0.5 * box.size
    lo = np.where(lo_p <= lo_d + REFINE_SEEN_M, 0.5 * (lo_p + lo_d), lo_d)
    hi = np.where(hi_p >= hi_d - REFINE_SEEN_M, 0.5 * (hi_p + hi_d), hi_d)
    on_table = box.center[2] - 0.5 * box.size[2] <= 1e-6
    center = box.center + box.R @ (0.5 * (lo + hi))
    size = hi - lo
    if on_table:
        top = center[2] + 0.5 * size[2]
        center[2], size[2] = 0.5 * top, top
    return canonical_yaw_box(center, size[:2], size[2], box.yaw)


#: amodal completion by the class's size (ours; see ``complete_hidden``). Measured (shipped
#: model; half-hidden objects, mean IoU, seeds 998 / 999 / 997 / 996 / 995 / 994): 0.417 / 0.572
#: / 0.501 / 0.349 / 0.436 / 0.521 without, 0.468 / 0.589 / 0.526 / 0.396 / 0.469 / 0.539 with;
#: objects >= 90 % visible level or up (seed 994: 0.746 -> 0.751). Counting only a nearer
#: surface outside the box as hiding (not the object's own) gave less: 0.459 / 0.596 / 0.527 /
#: 0.383 / 0.462 / 0.539. A side shorter than this share of the class's mean size may grow
COMPLETE_SHORT = 0.85
#: share of the samples beyond a face that must lie behind a nearer surface (or show no depth)
COMPLETE_HIDDEN_SHARE = 0.8
#: a sample is hidden when the depth image is this much nearer than the sample (metres)
COMPLETE_DEPTH_M = 0.01
#: how far towards the class's mean size a hidden side grows (1 = all the way)
COMPLETE_GAIN = 1.0


def complete_hidden(box: Box3D, mean_size_sorted: np.ndarray, scene, table_from_cam: np.ndarray,
                    order=None) -> Box3D:
    """Grow a lifted box (table frame, metres) towards its class's mean size where the growth
    would be out of the camera's sight. For each horizontal box axis whose side is shorter than
    ``COMPLETE_SHORT`` × the class's mean for that rank (``mean_size_sorted`` (3,) metres, large
    to small, as the size prior keeps them), each of its two faces is tested: samples in the slab
    the growth would add are projected into the depth image (``scene.camera``, ``table_from_cam``
    (4, 4)); if at least ``COMPLETE_HIDDEN_SHARE`` of them lie behind a nearer surface (or on a
    pixel without depth), the object could continue there unseen. The side grows by
    ``COMPLETE_GAIN`` × the shortfall, on its hidden face (split between them when both are
    hidden). A face the camera sees past (the table or background beyond it) stays: the object
    ends there. Vectorised over the samples of all faces (one projection). ``order`` (3,): the
    box axes from the one that should be longest to the shortest, where the box's own sizes do not
    tell (a lying can fitted along an axis as short as its diameter); default by size."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box

    size = np.asarray(box.size, float)
    rank = np.argsort(-size, kind="stable") if order is None else np.asarray(order, int)   # longest first
    target = np.empty(3)
    target[rank] = np.asarray(mean_size_sorted, float)
    grow = COMPLETE_GAIN * np.maximum(target - size, 0.0)
    grow[2] = 0.0                                            # the height is the side view's
    todo = [a for a in (0, 1) if size[a] < COMPLETE_SHORT * target[a] and grow[a] > 0.005]
    if not todo:
        return box
    g = np.linspace(0.15, 0.85, 3)
    t, u, w = (x.ravel() for x in np.meshgrid(g, g, g, indexing="ij"))
    faces = [(a, sign) for a in todo for sign in (-1.0, 1.0)]             # at most 4 faces
    loc = np.zeros((len(faces), t.size, 3))                               # box frame, metres
    for f, (a, sign) in enumerate(faces):
        loc[f, :, a] = sign * (0.5 * size[a] + t * grow[a])
        loc[f, :, 1 - a] = (u - 0.5) * size[1 - a]
        loc[f, :, 2] = (w - 0.5) * size[2]
    share = _hidden_share(box.center + loc @ box.R.T, scene, table_from_cam)
    hidden = dict(zip(faces, share >= COMPLETE_HIDDEN_SHARE, strict=True))
    lo, hi = -0.5 * size, 0.5 * size
    for a in todo:
        part = 0.5 if hidden[(a, -1.0)] and hidden[(a, 1.0)] else 1.0
        lo[a] -= part * grow[a] * hidden[(a, -1.0)]
        hi[a] += part * grow[a] * hidden[(a, 1.0)]
    center = box.center + box.R @ (0.5 * (lo + hi))         # only x, y move: z and height stand
    size = hi - lo
    return canonical_yaw_box(center, size[:2], size[2], box.yaw)


def complete_to_class(box: Box3D, category: str, model: "RCVModel", scene, table_from_cam: np.ndarray) -> Box3D:
    """``complete_hidden`` of ``box`` (table frame, metres; ``table_from_cam`` (4, 4)) towards the
    mean size of ``category`` in ``model``'s size prior; the box as it is for a class without one."""
    if category not in model.size_prior:
        return box
    return complete_hidden(box, np.exp(model.size_prior[category]["log_mean"]), scene, table_from_cam)


#: a lifted box whose bottom is this far above the table (metres) may stand on hidden ground
GROUND_MIN_GAP_M = 0.015
#: share of the gap's samples that must lie behind a nearer surface: lower than
#: ``COMPLETE_HIDDEN_SHARE``, as the object's own front face hides its body only ``COMPLETE_DEPTH_M``
#: behind it (the gap under a half-hidden box's cut top half: 0.63-1.0 of its samples behind,
#: tests/test_rcv_detect.py; a gap over the seen table: none)
GROUND_HIDDEN_SHARE = 0.6


def _hidden_share(samples_table: np.ndarray, scene, table_from_cam: np.ndarray) -> np.ndarray:
    """Per row of ``samples_table`` (f, s, 3) (table frame, metres): the share of its samples in
    front of which the depth image shows a nearer surface by ``COMPLETE_DEPTH_M`` (or no depth),
    among those the camera's image holds; 0 where none projects in front of the camera."""
    from goalgrasp_data.geometry.pointcloud import project_points
    from goalgrasp_data.geometry.transforms import transform_points

    f = samples_table.shape[0]
    H, W = scene.depth.shape[:2]
    pts_cam = transform_points(invert_rigid(table_from_cam), samples_table.reshape(-1, 3))
    uv, z = project_points(pts_cam, scene.camera.K)
    px = np.round(np.nan_to_num(uv, nan=-1.0)).astype(int)
    seen = np.isfinite(uv).all(1) & (z > 0)
    inside = seen & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    d = np.zeros(len(z))
    d[inside] = scene.depth[px[inside, 1], px[inside, 0]]
    behind = ((d <= 0) | ~np.isfinite(d) | (d < z - COMPLETE_DEPTH_M)) & seen
    return behind.reshape(f, -1).sum(1) / np.maximum(seen.reshape(f, -1).sum(1), 1)


def ground_hidden_bottoms(dets: list[Detection], model: RCVModel, scene, table_from_cam: np.ndarray) -> None:
    """Lower to the table (in place) the bottom of a lifted box (table frame, metres) that floats
    more than ``GROUND_MIN_GAP_M`` above it over space the camera cannot see: the side view saw
    only what stood above a nearer object (a roll of tape behind a box, boxed as its top arc; a
    tall can whose foot is hidden). The gap under the box is sampled (3 x 3 x 3 over its
    footprint and height); where at least ``GROUND_HIDDEN_SHARE`` of the samples lie behind a
    nearer surface and none lies inside another lifted box (a support: a stacked object, a bin
    around it), the box reaches down to the table and its class is voted again with the new size
    (``class_scores``). A gap the camera sees through (the table beyond it) stays: something the
    boxes do not hold carries the object. Vectorised over the boxes (one projection)."""
    from goalgrasp_data.geometry.box3d import canonical_yaw_box, stack_boxes

    live = [d for d in dets if d.box_table is not None]
    if not live:
        return
    bottom = np.array([d.box_table.center[2] - 0.5 * d.box_table.size[2] for d in live])
    todo = np.flatnonzero(bottom > GROUND_MIN_GAP_M)
    if not len(todo):
        return
    g = np.linspace(0.15, 0.85, 3)
    u, v, t = (x.ravel() for x in np.meshgrid(g, g, g, indexing="ij"))
    c, sz, R = stack_boxes([d.box_table for d in live])
    loc = np.zeros((len(todo), u.size, 3))                    # box frame, metres
    loc[:, :, 0] = (u - 0.5) * sz[todo, 0:1]
    loc[:, :, 1] = (v - 0.5) * sz[todo, 1:2]
    samples = c[todo, None, :] + np.einsum("kij,ksj->ksi", R[todo], loc)
    samples[:, :, 2] = t * bottom[todo, None]                 # between the table and the bottom
    share = _hidden_share(samples, scene, table_from_cam)
    occupied = points_in_boxes(samples.reshape(-1, 3), c, sz, R).reshape(len(todo), u.size, len(live))
    occupied[np.arange(len(todo)), :, todo] = False           # its own box does not reach there
    ground = (share >= GROUND_HIDDEN_SHARE) & ~occupied.any(axis=(1, 2))
    for i in todo[ground]:
        d = live[i]
        b = d.box_table
        top = b.center[2] + 0.5 * b.size[2]
        d.box_table = canonical_yaw_box(np.array([b.center[0], b.center[1], 0.5 * top]), b.size[:2], top, b.yaw)
        if d.votes is not None and model.size_prior:
            d.category = voted_class(model, d.votes, d.box_table.size)


def no_box_without_points(dets: list[Detection], step: str) -> list[Detection]:
    """The rule every pass of RCV keeps: a detection whose box holds no depth points (its
    ``points_table`` None or empty) keeps no box; its ``stop`` says so, after which ``step``, and
    what it said before. In place; returns ``dets``. Run after each pass, so no later pass (nor a
    caller: grasps, the dataset) meets a box it cannot measure (two bars of a real capture stopped
    at "no top view detection at level 2" kept a box of 0 points, and ``merge_split_bars`` failed)."""
    for d in dets:
        if d.box_table is not None and (d.points_table is None or len(d.points_table) == 0):
            d.box_table, d.points_table = None, None
            d.stop = f"its box holds no depth points after {step}" + (f" (was: {d.stop})" if d.stop else "")
    return dets


def kept_summary(dets: list[Detection]) -> str:
    """One line: how many detections kept a box, and why the others did not (their ``stop``
    reasons counted, each reason with its numbers written N and what it says in parentheses or
    after a colon left out, so "duplicate of detection 3 (...)" and "... of detection 7 (...)"
    count as one reason)."""
    import re
    from collections import Counter

    def reason(stop: str) -> str:
        r = re.split(r"\s*[(:]", stop or "no reason", maxsplit=1)[0]
        return re.sub(r"(?<![\w.])-?\d+(\.\d+)?\b", "N", r).strip()

    kept = sum(d.box_table is not None for d in dets)
    why = Counter(reason(d.stop) for d in dets if d.box_table is None)
    rest = "; ".join(f"{n} {r}" for r, n in why.most_common())
    return f"kept {kept} box{'es' if kept != 1 else ''} of {len(dets)} detections" + (f" (no box: {rest})" if rest else "")


def detect_scene(scene, model: RCVModel, table_from_cam: np.ndarray, conf: float | None = None,
                 max_levels: int = MAX_LEVELS, iou_stop: float = 0.95, timings: dict | None = None,
                 refine: bool = True, use_size_prior: bool = True, proposals: bool = True,
                 complete: bool = True, fit_round: bool = True, extent: bool = True,
                 without: tuple = ()) -> list[Detection]:
    """Run RCV on one capture (see the module docstring). ``table_from_cam`` (4, 4) metres.
    ``conf`` is the front-view threshold (default: the model's ``detect_conf``). ``refine``
    corrects the final boxes with ``refine_with_points``; ``use_size_prior`` weighs the class vote
    by ``size_log_likelihood`` when the model has a size prior. ``proposals``: a second pass
    lifts boxes around the points no detection explained (``point_proposals``), with
    confidence ``PROPOSAL_CONF``, for objects the front detector missed. ``complete``: boxes
    short of their class's mean size grow where the camera cannot see (``complete_hidden``);
    ``points_table`` stays the points of the box before it grew. ``fit_round``: then boxes of
    round classes move onto the body their points show (``fit_round_bodies``). Then the passes
    of ``rcv.passes.AFTER_NETWORK`` (boxes only on the table, ``unknown:`` boxes for the blobs no
    detection explains, each box's support), leaving out those named in ``without``; ``extent``
    False: no box is dropped for lying beyond the table's visible extent (a workspace restricts
    the points instead)."""
    front = model.predict("front", [scene.rgb], model.detect_conf if conf is None else conf, timings)[0]
    boxes, cls, confs, fvotes = group_front(front, len(model.classes))
    args = (max_levels, iou_stop, timings, refine, use_size_prior)
    dets = _lift_front_boxes(scene, model, table_from_cam, boxes, cls, confs, fvotes, *args)
    if proposals:
        pb = point_proposals(scene, [d.box_table for d in dets if d.box_table is not None], table_from_cam)
        extra = _lift_front_boxes(scene, model, table_from_cam, pb, np.zeros(len(pb), int),
                                  np.full(len(pb), PROPOSAL_CONF), np.zeros((len(pb), len(model.classes))),
                                  min(max_levels, PROPOSAL_LEVELS), *args[1:])
        for d in extra:
            d.source = "points"
        dets += extra
    dets = no_box_without_points(suppress_duplicates(dets), "duplicates")
    if complete:
        ground_hidden_bottoms(dets, model, scene, table_from_cam)
        for d in dets:
            if d.box_table is not None:
                d.box_table = complete_to_class(d.box_table, d.category, model, scene, table_from_cam)
        no_box_without_points(dets, "completion")
    if fit_round:
        fit_round_bodies(dets, model, scene, table_from_cam)
        no_box_without_points(dets, "round and bar fits")
    if proposals:
        drop_unsized_proposals(dets, model)
    dets = no_box_without_points(suppress_explained(dets), "explained points")
    from goalgrasp_data.rcv.passes import AFTER_NETWORK, Context, run_passes

    return run_passes(dets, Context(scene, model, table_from_cam, extent=extent), AFTER_NETWORK, without)


def round_kind(category) -> str | None:
    """The round body (``geometry.round_fit.ROUND_KINDS``) a catalogue entry's box is fitted to,
    or None: spheres an ellipsoid; cylinders a cylinder; a container a cylinder, or its rim when
    it is open at the top (with a handle, the rim at the box's body end); rings their outer wall
    (the inner one, seen through the hole, pulled a plain cylinder's circle inwards: seed 303
    tape top-5 M x beta 0.47 -> 0.43); curved bodies a bent tube (seed 101 cucumbers 0.41 ->
    0.84; a banana's arc is refused as too bent and keeps its box). None for a closed container
    with a handle, tools and boxes."""
    shape = str(category.shape_class)
    params = category.grasp if isinstance(getattr(category, "grasp", None), dict) else {}
    if shape == "sphere":
        return "ellipsoid"
    if shape == "cylinder":
        return "cylinder"
    if shape == "ring":
        return "ring"
    if shape == "curved":
        return "tube"
    if shape == "container":
        if params.get("handle"):
            return "handle_rim" if params.get("open_top") else None
        return "rim" if params.get("open_top") else "cylinder"
    return None


def _round_kinds(classes: list[str], catalogue) -> dict:
    """{class: ``round_kind``} for the model's ``classes`` that ``catalogue`` has and that are
    round ({} without a catalogue)."""
    if catalogue is None:
        return {}
    return {c: k for c in classes if c in catalogue.names() and (k := round_kind(catalogue[c])) is not None}


def _shape_classes(classes: list[str], catalogue, shape: str) -> set:
    """The model's ``classes`` that ``catalogue`` has with shape class ``shape`` (none without a
    catalogue)."""
    if catalogue is None:
        return set()
    return {c for c in classes if c in catalogue.names() and str(catalogue[c].shape_class) == shape}


def _default_catalogue():
    """The shipped catalogue, or None where it cannot be read."""
    from goalgrasp_data.synth.catalogue import load_catalogue

    try:
        return load_catalogue()
    except ConfigError:                              # pragma: no cover - the shipped catalogue
        return None


#: a bar's fit may be this many standard deviations of its class's log size longer or wider
#: than the class's mean (plus ``BAR_WIDTH_NOISE_M`` across: depth noise at a pen's edges)
BAR_SIZE_STD = 2.0
BAR_WIDTH_NOISE_M = 0.004


def _bar_limits(prior: dict) -> tuple[float, float]:
    """(max_length, max_width) metres of a bar class's fitted box from its size prior."""
    m, sd = np.asarray(prior["log_mean"], float), np.asarray(prior.get("log_std", [0.0] * 3), float)
    top = np.exp(m + BAR_SIZE_STD * sd)
    return float(top[0]), float(top[1] + BAR_WIDTH_NOISE_M)


def _scene_points_above_table(scene, table_from_cam: np.ndarray) -> np.ndarray:
    """Every valid depth point of ``scene`` (table frame, metres) higher than the table's fringe
    (``rcv.labels.TABLE_CLEAR_M``), as the detections' own points are taken."""
    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.geometry.transforms import transform_points
    from goalgrasp_data.rcv.labels import TABLE_CLEAR_M

    pts = transform_points(table_from_cam, backproject(scene.depth, scene.camera.K)[0])
    return pts[pts[:, 2] >= TABLE_CLEAR_M]


def fit_bars(dets: list[Detection], model: RCVModel, scene=None, table_from_cam=None, merge: bool = True) -> None:
    """Box each detection that is a thin object lying on the table along the line its points show
    (``geometry.box_fit.fit_bar``; table frame, metres), in place. A detection of a bar class
    (``model.bar_classes``) whose points make a bar within its class's limits (``_bar_limits``)
    takes the bar's box; one of another class whose points make a bar as thin as a bar class
    allows is voted again with the bar's size (``class_scores``) and, where a bar class wins,
    takes that class and the box. With ``scene`` and ``table_from_cam`` (4, 4) the bar grows along
    its line over the scene's points to its class's length (a pen boxed 0.10 m long of its 0.16 m),
    and the detection's points become the scene's points in the new box (5 mm margin, as
    ``_lift_front_boxes`` takes them); a round bar then takes a lying cylinder's cross-section
    (``fit_round_box``, refused by a screw's head), and a hidden end grows by the class's length
    (``complete_hidden``). Measured (docs/rcv.md, step 11 *Bars*): held-out objects >= 90 %
    visible 0.727 -> 0.782 mean IoU (seed 999), 0.771 -> 0.802 (seed 996). Then, with ``scene`` and
    ``merge``, two boxes of one bar seen in two parts become one (``merge_split_bars``): a caller
    whose detections are known to be distinct objects (instance masks) passes ``merge=False``."""
    from goalgrasp_data.geometry.box_fit import fit_bar

    limits = {c: _bar_limits(model.size_prior[c]) for c in model.bar_classes if c in model.size_prior}
    if not limits:
        return
    widest = max(w for _, w in limits.values())
    scene_pts = None
    for d in dets:
        if d.box_table is None or d.points_table is None:
            continue
        is_bar = d.category in limits
        if not is_bar and (d.votes is None or not model.size_prior):
            continue
        if scene is not None and scene_pts is None:
            scene_pts = _scene_points_above_table(scene, table_from_cam)
        length, width = limits[d.category] if is_bar else (max(v for v, _ in limits.values()), widest)
        fit, info = fit_bar(d.box_table, d.points_table, scene_pts, length, width)
        if not info["fitted"]:
            continue
        if not is_bar:
            best = voted_class(model, d.votes, fit.size)
            if best not in limits or fit.size[1] > limits[best][1] or fit.size[0] > limits[best][0]:
                continue
            d.category = best
        _take_bar(d, fit, scene_pts, model, scene, table_from_cam)
    no_box_without_points(dets, "bar fits")
    if scene is not None and merge:
        merge_split_bars(dets, model, limits, scene, table_from_cam, scene_pts)


def _take_bar(d: Detection, fit: Box3D, scene_pts, model: RCVModel, scene, table_from_cam) -> None:
    """Detection ``d`` takes the bar box ``fit`` (table frame, metres), in place: its points become
    the scene's points ``scene_pts`` (table frame) in the box (5 mm margin, as
    ``_lift_front_boxes`` takes them), a round bar takes a lying cylinder's cross-section, and with
    ``scene`` and ``table_from_cam`` (4, 4) a hidden end grows by the class's length."""
    from goalgrasp_data.geometry.round_fit import fit_round_box

    if scene_pts is not None:
        keep = points_in_boxes(scene_pts, [fit.center], [fit.size], [fit.R], margin=0.005)[:, 0]
        d.points_table = scene_pts[keep]
    # a round bar (a pen) then takes its cross-section from a lying cylinder's fit: its seen
    # points lean to the camera's side, 1-2 mm off its axis; a screw's head makes the fit refuse
    cyl, cinfo = fit_round_box(fit, d.points_table, "cylinder")
    d.box_table = cyl if cinfo["fitted"] and cinfo.get("axis") == 0 else fit
    if scene is not None:
        # a bar cut by an occluder grows by its class's length where the camera cannot see,
        # as the detector's amodal box had (a half-hidden screw: 0.056 m of its 0.097 seen)
        d.box_table = complete_hidden(d.box_table, class_mean_sorted(model, d.category), scene, table_from_cam,
                                      order=[0, 1, 2])


#: two bar boxes of one class are one bar split by an occluder when their axes differ by at most
#: this many degrees (a short part's axis is uncertain: a part 2.5 times as long as wide, the least
#: a bar fit takes, leaves 22 degrees), the shorter's centre lies within the class's width of the
#: longer's line, they reach no longer than the class's length together, and the gap between them
#: is hidden
MERGE_BAR_ANGLE_DEG = 30.0
#: percentiles of a part's points along the line that give its seen ends
MERGE_EXTENT_PCT = (1.0, 99.0)
#: samples per centimetre along the gap between two parts of a bar (``merge_split_bars``)
MERGE_GAP_SAMPLES_PER_CM = 4


def _bar_axis(b: Box3D) -> np.ndarray:
    """The unit long axis (2,) in the table plane of a lying bar's box (table frame)."""
    a = b.R[:2, int(np.argmax(b.size[:2]))]
    return a / max(np.linalg.norm(a), 1e-12)


def merge_split_bars(dets: list[Detection], model: RCVModel, limits: dict, scene, table_from_cam: np.ndarray,
                     scene_pts: np.ndarray | None = None) -> None:
    """One bar seen in two parts is boxed as one (in place; table frame, metres). A pen or screw
    lying behind a narrower object shows its two ends, and RCV lifts each as a short bar of the
    same class (seed 202 scene 14: a screw 86 mm long, its middle hidden by a jar, boxed twice,
    26 degrees apart, one box grown 26 mm past the tip). Two boxes of one bar class (``limits``:
    class -> (max length, max width), ``_bar_limits``) are merged when their axes are within
    ``MERGE_BAR_ANGLE_DEG``, the shorter's centre lies within the class's width of the longer's
    line, their seen points span no more than the class's length along it, and the gap between
    them along the line, sampled at half the bars' height, is hidden by a nearer surface
    (``_hidden_share`` at least ``COMPLETE_HIDDEN_SHARE``; no gap: they overlap). The union of
    their points is boxed again along its line (``fit_bar``, gaps allowed), the more confident
    detection takes the box (``_take_bar``) and the other loses its box (``stop`` says where the
    box it joined lies).
    ``scene_pts``: the scene's points above the table (table frame), taken here when None."""
    from goalgrasp_data.geometry.box_fit import fit_bar

    bars = [i for i, d in enumerate(dets) if d.box_table is not None and d.points_table is not None
            and d.category in limits and d.box_table.size[2] < min(d.box_table.size[:2].max(), limits[d.category][1])]
    cos_max = np.cos(np.radians(MERGE_BAR_ANGLE_DEG))
    for a, i in enumerate(bars):
        for j in bars[a + 1:]:
            di, dj = dets[i], dets[j]
            if di.box_table is None or dj.box_table is None or di.category != dj.category:
                continue
            length, width = limits[di.category]
            bi, bj, pi, pj = di.box_table, dj.box_table, di.points_table, dj.points_table
            if bj.size.max() > bi.size.max():            # the longer part's line is the bar's
                bi, bj, pi, pj = bj, bi, pj, pi
            ax, aj = _bar_axis(bi), _bar_axis(bj)
            if abs(ax @ aj) < cos_max:
                continue
            nrm = np.array([-ax[1], ax[0]])
            if abs((bj.center[:2] - bi.center[:2]) @ nrm) > width:
                continue
            # each part's seen extent along the line (its box may have grown into hidden space)
            lo_i, hi_i = np.percentile((pi[:, :2] - bi.center[:2]) @ ax, MERGE_EXTENT_PCT)
            lo_j, hi_j = np.percentile((pj[:, :2] - bi.center[:2]) @ ax, MERGE_EXTENT_PCT)
            if max(hi_i, hi_j) - min(lo_i, lo_j) > length:
                continue
            gap0, gap1 = (hi_i, lo_j) if lo_j > hi_i else (hi_j, lo_i)
            if gap1 > gap0:                           # a gap: it must be hidden space
                n = max(int(np.ceil((gap1 - gap0) * 100 * MERGE_GAP_SAMPLES_PER_CM)), 2)
                t = np.linspace(gap0, gap1, n)
                side = (0.5 * (bi.center[:2] + bj.center[:2]) - bi.center[:2]) @ nrm
                xy = bi.center[:2] + np.outer(t, ax) + side * nrm
                z = 0.25 * (bi.size[2] + bj.size[2])
                samples = np.c_[xy, np.full(n, z)][None]
                if _hidden_share(samples, scene, table_from_cam)[0] < COMPLETE_HIDDEN_SHARE:
                    continue
            keep, drop = (i, j) if di.confidence >= dj.confidence else (j, i)
            if scene_pts is None:
                scene_pts = _scene_points_above_table(scene, table_from_cam)
            union = np.concatenate([di.points_table, dj.points_table])
            fit, info = fit_bar(dets[keep].box_table, union, scene_pts, length, width, min_fill=0.0)
            if not info["fitted"] or fit.size.max() > length:
                continue
            _take_bar(dets[keep], fit, scene_pts, model, scene, table_from_cam)
            dets[drop].box_table, dets[drop].points_table = None, None
            x, y = dets[keep].box_table.center[:2]
            dets[drop].stop = (f"merged into the more confident {dets[keep].category} box at ({x:.3f}, {y:.3f}) m "
                               "(table frame): one bar seen in two parts")


def _revote_by_footprint(d: Detection, model: RCVModel) -> None:
    """A detection of a class that is not a box whose upper points fill a rectangle
    (``fit_footprint``) is voted again with that rectangle's size (``class_scores``); where a box
    class then wins, it takes that class (the footprint fit follows in ``fit_round_bodies``).
    A small box standing on its end, 0.085 x 0.039 m, boxed 0.086 x 0.064 and classed as a jar,
    reads as the small box it is once its footprint is measured."""
    from goalgrasp_data.geometry.box_fit import fit_footprint

    fit, info = fit_footprint(d.box_table, d.points_table)
    if not info["fitted"]:
        return
    best = voted_class(model, d.votes, fit.size)
    if best in model.footprint_classes:
        d.category = best


#: a lying cylinder's class is elongated when its mean length is this many times its diameter:
#: its fitted box then completes its length along the fitted axis (``fit_round_bodies``)
LYING_ELONGATED = 1.15


def fit_round_bodies(dets: list[Detection], model: RCVModel, scene=None, table_from_cam=None,
                     merge_bars: bool = True) -> None:
    """Fit each lifted box of a round class (``model.round_kinds``) to the body its points show
    (``geometry.round_fit.fit_round_box``, table frame, metres), in place; a box whose fit is not
    trusted stays. Measured on 3 x 40 scenes (seeds 101 / 202 / 303, docs/rcv.md): RCV-box top-5
    M x beta 0.448 / 0.521 / 0.541 without, 0.533 / 0.579 / 0.584 with it. With ``scene`` and
    ``table_from_cam`` (4, 4), a lying cylinder of an elongated class (``LYING_ELONGATED``) whose
    fitted length falls short of its class's grows along its fitted axis where the camera cannot
    see (``complete_hidden``): a box as long as it is wide reads as an upright can to the grasp
    generator. A box of a box class (``model.footprint_classes``) turns to the rectangle of its
    upper points (``geometry.box_fit.fit_footprint``) and then completes its hidden sides again
    with ``scene``; so does a ring standing on its edge before its ring fit (its yaw; seeds 101 /
    202 / 303 RCV-box top-5 M x beta 0.592 / 0.603 / 0.613 -> 0.592 / 0.611 / 0.619). Tools
    lying on the table are boxed along their line first (``fit_bars``; 0.592 / 0.610 / 0.619 ->
    0.613 / 0.619 / 0.634). ``merge_bars``: as ``fit_bars``' ``merge``."""
    from goalgrasp_data.geometry.box_fit import fit_footprint
    from goalgrasp_data.geometry.round_fit import fit_round_box, round_axis

    fit_bars(dets, model, scene, table_from_cam, merge=merge_bars)
    for d in dets:
        if d.box_table is None or d.points_table is None:
            continue
        if (d.category not in model.footprint_classes and d.category not in model.bar_classes
                and d.votes is not None and model.size_prior):
            _revote_by_footprint(d, model)
        if d.category in model.footprint_classes:
            d.box_table, info = fit_footprint(d.box_table, d.points_table)
            if info["fitted"] and scene is not None:
                d.box_table = complete_to_class(d.box_table, d.category, model, scene, table_from_cam)
        kind = model.round_kinds.get(d.category)
        axis = None
        if kind == "ring" and round_axis(d.box_table.size) != 2:
            # a ring standing on its edge: its upper points' rectangle gives the yaw the ring fit
            # keeps, and its axis stays the thinner horizontal side (a cut footprint can look round)
            d.box_table, axis = fit_footprint(d.box_table, d.points_table)[0], 1
        lying = None
        if kind == "cylinder" and d.category in model.size_prior:
            # an elongated class's box as high as the class's diameter lies, however square its
            # footprint looks (a small can half hidden, boxed 0.066 x 0.061 of its 0.099 x 0.063)
            mean = class_mean_sorted(model, d.category)
            h = d.box_table.size[2]
            if mean[0] >= LYING_ELONGATED * mean[1] and abs(h - mean[1]) < abs(h - mean[0]):
                lying = True
        if kind:
            d.box_table, info = fit_round_box(d.box_table, d.points_table, kind, _axis=axis, lying=lying)
            prior = model.size_prior.get(d.category) if scene is not None else None
            if info.get("axis") is not None and prior is not None:
                mean = class_mean_sorted(model, d.category)
                if mean[0] >= LYING_ELONGATED * mean[1]:
                    a = info["axis"]
                    d.box_table = complete_hidden(d.box_table, mean, scene, table_from_cam, order=[a, 1 - a, 2])


#: mode 2: a front box whose class vote before lifting (front detector + crop classifier) ranks
#: the target's class among its best ``TARGET_TOPK`` gets the full recursion (see ``detect_target``)
TARGET_TOPK = 2


def target_front_indices(target, classes: list[str], fvotes: np.ndarray) -> np.ndarray:
    """Indices of the front boxes mode 2 lifts for ``target``: an integer object id picks box
    ``id - 1`` (ids are 1-based, in ``detect_scene``'s order); a class name picks the boxes whose
    vote ``fvotes`` (k, n_classes) ranks it among the best ``TARGET_TOPK``. Raises ``ConfigError``
    for a class the model does not know."""
    k = len(fvotes)
    if isinstance(target, (int, np.integer)) or (isinstance(target, str) and target.isdigit()):
        i = int(target) - 1
        return np.array([i] if 0 <= i < k else [], int)
    if target not in classes:
        raise ConfigError(f"target {target!r} is not one of the model's classes {classes}")
    if k == 0:
        return np.zeros(0, int)
    c = classes.index(target)
    rank = (fvotes > fvotes[:, c:c + 1]).sum(axis=1)          # classes voted above the target's
    return np.flatnonzero(rank < TARGET_TOPK)


def detect_target(scene, model: RCVModel, table_from_cam: np.ndarray, target, conf: float | None = None,
                  max_levels: int = MAX_LEVELS, iou_stop: float = 0.95, timings: dict | None = None,
                  refine: bool = True, use_size_prior: bool = True,
                  complete: bool = True, fit_round: bool = True, extent: bool = True,
                  without: tuple = ()) -> tuple[list[Detection], list[Box3D]]:
    """Mode 2 of RCV (one target): lift only what the target's grasps need. ``table_from_cam``
    (4, 4) metres; ``target`` a class name or a 1-based object id (as ``detect_scene`` numbers them).

    The front detector and the crop classifier run on the whole image as in ``detect_scene`` (the
    same calls, so the same outputs); the front boxes the target may be (``target_front_indices``)
    get the full recursion, refinement and completion; the other objects get only their points'
    extent (``neighbour_boxes``) for Eq. 5 and the gripper filters. Returns ``(detections,
    neighbours)``: one Detection per front box, in ``detect_scene``'s order (so ids agree), the
    boxes not lifted with ``stop`` "not lifted: mode 2 ...", and the neighbours' boxes (table
    frame). A class target also gets the blobs of points no lifted box holds that the crop
    classifier ranks as the target (``TARGET_TOPK``) lifted as point proposals (one level,
    appended after the front boxes); the other blobs stay neighbours. An id beyond the front
    boxes (a point proposal of mode 1) runs ``detect_scene`` in full, and so does a class target
    that none of these boxes turns out to be (mode 2 never finds less than mode 1; a scene
    without the target pays for both).

    Against ``detect_scene``: a lifted box equals mode 1's up to the cross-view detectors'
    float32 noise between batch sizes (~1e-5 px), except where mode 1 suppresses it as a
    duplicate of another object (``suppress_duplicates``, ``suppress_explained``), and an object whose class reaches the target only at a later
    level is a neighbour here; a point proposal is lifted from its blob here, which mode 1 cuts
    by all the lifted boxes, so its box may differ (docs/rcv.md). The passes after it are
    ``rcv.passes.AFTER_TARGET`` (``extent`` and ``without`` as in ``detect_scene``)."""
    front = model.predict("front", [scene.rgb], model.detect_conf if conf is None else conf, timings)[0]
    boxes, cls, confs, fvotes = group_front(front, len(model.classes))
    probs = model.classify(scene.rgb, boxes, timings)             # the same batch as mode 1's
    votes = fvotes + CLS_WEIGHT * probs if probs is not None else fvotes
    idx = target_front_indices(target, model.classes, votes)
    is_id = not (isinstance(target, str) and not target.isdigit())
    if is_id and len(idx) == 0 and int(target) > len(boxes):     # a point proposal: only mode 1 knows it
        dets = detect_scene(scene, model, table_from_cam, conf, max_levels, iou_stop, timings, refine,
                            use_size_prior, True, complete, fit_round, extent=extent, without=without)
        return dets, []
    dets = [Detection(model.classes[int(c)], float(s), b, stop="not lifted: mode 2 lifts only the target's boxes")
            for b, c, s in zip(boxes, cls, confs, strict=True)]
    lifted = _lift_front_boxes(scene, model, table_from_cam, boxes[idx], cls[idx], confs[idx], fvotes[idx],
                               max_levels, iou_stop, timings, refine, use_size_prior,
                               None if probs is None else probs[idx])
    lifted = no_box_without_points(suppress_duplicates(lifted), "duplicates")
    if complete:
        ground_hidden_bottoms(lifted, model, scene, table_from_cam)
        for d in lifted:
            if d.box_table is not None:
                d.box_table = complete_to_class(d.box_table, d.category, model, scene, table_from_cam)
        no_box_without_points(lifted, "completion")
    for i, d in zip(idx, lifted, strict=True):
        dets[int(i)] = d
    held = [d.box_table for d in lifted if d.box_table is not None]
    nb, pb = _neighbour_blobs(scene, held, table_from_cam)
    if not is_id and len(pb):
        # blobs the crop classifier may call the target are lifted as mode 1 lifts point proposals
        pprobs = model.classify(scene.rgb, pb, timings)
        pv = CLS_WEIGHT * pprobs if pprobs is not None else np.zeros((len(pb), len(model.classes)))
        pick = target_front_indices(target, model.classes, pv)
        extra = _lift_front_boxes(scene, model, table_from_cam, pb[pick], np.zeros(len(pick), int),
                                  np.full(len(pick), PROPOSAL_CONF), np.zeros((len(pick), len(model.classes))),
                                  min(max_levels, PROPOSAL_LEVELS), iou_stop, timings, refine, use_size_prior,
                                  None if pprobs is None else pprobs[pick])
        for d in extra:
            d.source = "points"
        suppress_duplicates(lifted + extra)
        for j, d in zip(pick, extra, strict=True):
            if d.box_table is not None:
                if complete:
                    d.box_table = complete_to_class(d.box_table, d.category, model, scene, table_from_cam)
                nb[int(j)] = None                       # lifted: its own box stands for the blob
        dets += extra
    if not is_id and not any(d.category == target and d.box_table is not None for d in dets):
        # none of the cheap path's boxes is the target: what mode 1 finds only with every object
        # lifted (a blob that is the target once its neighbours' boxes cut it out) it finds here too
        return detect_scene(scene, model, table_from_cam, conf, max_levels, iou_stop, timings, refine,
                            use_size_prior, True, complete, fit_round, extent=extent, without=without), []
    if fit_round:                                 # as mode 1: after completion, on every lifted box
        fit_round_bodies(dets, model, scene, table_from_cam)
    drop_unsized_proposals(dets, model)
    dets = no_box_without_points(dets, "round and bar fits")
    from goalgrasp_data.rcv.passes import AFTER_TARGET, Context, run_passes

    ctx = Context(scene, model, table_from_cam, extent=extent)
    return run_passes(dets, ctx, AFTER_TARGET, without), [b for b in nb if b is not None]


#: second pass (measured on three held-out sets, shipped model; docs/decisions.md): half-hidden
#: objects found 66 % -> 79 % (seed 997), mean IoU 0.421 -> 0.504; objects >= 90 % visible
#: unchanged or better. Below the front detector's own confidences, so a proposal never
#: outranks a detection in 3D suppression or in AP
PROPOSAL_CONF = 0.02
#: recursion levels for proposals (two bought nothing on seed 997: 0.505 / 0.695 against 0.512 / 0.696)
PROPOSAL_LEVELS = 1
#: pixels whose points (table frame) are higher than this may seed a proposal (the table's fringe is not)
PROPOSAL_MIN_Z_M = 0.008
#: points within this of a detected box are explained by it
PROPOSAL_MARGIN_M = 0.01
#: the smallest blob of such pixels (full-resolution count, after a 3 x 3 opening) that becomes a
#: proposal: 80 finds half-hidden lying screws (88-140 pixels after the opening; seed 303's two
#: occluded targets), with ``PROPOSAL_MIN_SIZE_LL`` refusing what it adds that no class fits
PROPOSAL_MIN_PIXELS = 80
#: a proposal's final box must fit its class's sizes at least this well (``size_log_likelihood``):
#: a proposal has no front detection behind it, and what fits no class is a piece of something
#: (a mug's handle left outside its box, boxed 0.099 x 0.015 x 0.061 and classed a screw). On
#: seeds 101 / 202 / 303 every proposal matching no object (IoU < 0.1; 11) scored -6.0 or less,
#: every one matching its object (IoU >= 0.25; 16) -1.8 or more
PROPOSAL_MIN_SIZE_LL = -4.0
#: the mask is built on every PROPOSAL_STRIDE-th row and column (a proposal only needs a blob's extent)
PROPOSAL_STRIDE = 2


def _free_blobs(scene, boxes_table: list[Box3D], table_from_cam: np.ndarray):
    """The blobs of pixels whose points (table frame, metres) are above the table and in none of
    ``boxes_table`` (grown by ``PROPOSAL_MARGIN_M``), on every ``PROPOSAL_STRIDE``-th pixel: a
    3 x 3 opening of that mask and its 8-connected components (OpenCV) of at least
    ``PROPOSAL_MIN_PIXELS`` (full-resolution count). Returns ``(pts (n, 3), label (n,), stats
    (k, 5), ids (k,))``: the free points, each one's component label in the opened mask (0: none),
    and the OpenCV stats and labels of the components kept."""
    import cv2

    from goalgrasp_data.geometry.pointcloud import backproject
    from goalgrasp_data.geometry.transforms import transform_points

    H, W = scene.depth.shape[:2]
    S = PROPOSAL_STRIDE
    pts, px = backproject(scene.depth, scene.camera.K, stride=S)
    px = px // S
    pts = transform_points(table_from_cam, pts)
    free = pts[:, 2] > PROPOSAL_MIN_Z_M
    if boxes_table and free.any():
        held = points_in_boxes(pts[free], [b.center for b in boxes_table], [b.size for b in boxes_table],
                               [b.R for b in boxes_table], margin=PROPOSAL_MARGIN_M).any(axis=1)
        free[np.flatnonzero(free)[held]] = False
    mask = np.zeros(((H + S - 1) // S, (W + S - 1) // S), np.uint8)
    mask[px[free, 1], px[free, 0]] = 1
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    _, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] * S * S >= PROPOSAL_MIN_PIXELS)
    big = big[big > 0]
    return pts[free], lab[px[free, 1], px[free, 0]], stats[big], big


def drop_unsized_proposals(dets: list[Detection], model: RCVModel) -> None:
    """Take the box (in place; ``stop`` says why) of each point proposal (``source`` "points")
    whose final box fits its class's sizes worse than ``PROPOSAL_MIN_SIZE_LL``
    (``size_log_likelihood``; table frame, metres). Front detections keep theirs: the front
    detector saw them. Without a size prior nothing changes."""
    if not model.size_prior:
        return
    for d in dets:
        if d.source != "points" or d.box_table is None or d.category not in model.size_prior:
            continue
        ll = float(size_log_likelihood(d.box_table.size, model.size_prior, [d.category])[0])
        if ll < PROPOSAL_MIN_SIZE_LL:
            d.box_table, d.points_table = None, None
            d.stop = (f"a point proposal whose box fits no {d.category}'s size (log-likelihood {ll:.1f} < "
                      f"{PROPOSAL_MIN_SIZE_LL})")


def point_proposals(scene, boxes_table: list[Box3D], table_from_cam: np.ndarray) -> np.ndarray:
    """Front boxes (k, 4) xyxy pixels around the blobs of pixels whose points (table frame,
    metres) are above the table and in none of ``boxes_table`` (grown by ``PROPOSAL_MARGIN_M``):
    a 3 x 3 opening of that pixel mask (on every ``PROPOSAL_STRIDE``-th pixel), its 8-connected
    components (OpenCV) of at least
    ``PROPOSAL_MIN_PIXELS``, each bounding box grown by 15 % and 3 px (``_free_blobs``). The cross
    views then lift them like front boxes, and the crop classifier and the cross views give their class."""
    _, _, st, _ = _free_blobs(scene, boxes_table, table_from_cam)
    return _blob_front_boxes(st, scene.depth.shape[:2])


def _blob_front_boxes(stats: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Front boxes (k, 4) xyxy pixels of ``_free_blobs``' component stats (grown by 15 % and 3 px)."""
    import cv2

    H, W = hw
    S = PROPOSAL_STRIDE
    st = np.asarray(stats, np.float64)
    if len(st) == 0:
        return np.zeros((0, 4))
    lo = S * st[:, [cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP]]
    hi = lo + S * st[:, [cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT]] - 1
    pad = 0.15 * (hi - lo) + 3
    return np.concatenate([np.maximum(lo - pad, 0), np.minimum(hi + pad, [W - 1, H - 1])], 1)


def neighbour_boxes(scene, boxes_table: list[Box3D], table_from_cam: np.ndarray) -> list[Box3D]:
    """Mode 2's other objects, from their points' extent alone (no cross-view detection): one
    yaw box (table frame, metres; ``yaw_box_from_points``, down to the table) around each blob of
    above-table points that none of ``boxes_table`` holds (``_free_blobs``, the blobs
    ``point_proposals`` would lift). Objects that touch merge into one box. Enough for the
    target's Eq. 5 clearance and gripper filters; a box covers what the camera saw of its
    objects, not what hides behind them. Vectorised over points; one box per blob."""
    boxes, _ = _neighbour_blobs(scene, boxes_table, table_from_cam)
    return [b for b in boxes if b is not None]


def _neighbour_blobs(scene, boxes_table, table_from_cam):
    """``neighbour_boxes`` per blob (None for a blob of fewer than 3 points) and the blobs' front
    boxes (k, 4) pixels (``_blob_front_boxes``)."""
    from goalgrasp_data.geometry.box3d import yaw_box_from_points

    pts, lab, st, ids = _free_blobs(scene, boxes_table, table_from_cam)
    fb = _blob_front_boxes(st, scene.depth.shape[:2])
    if len(ids) == 0:
        return [], fb
    keep = np.isin(lab, ids)
    pts, lab = pts[keep], lab[keep]
    order = np.argsort(lab, kind="stable")
    pts, lab = pts[order], lab[order]
    starts = np.searchsorted(lab, ids, side="left")
    ends = np.searchsorted(lab, ids, side="right")
    return [yaw_box_from_points(pts[a:b], z_min=0.0) if b - a >= 3 else None
            for a, b in zip(starts, ends, strict=True)], fb


def _lift_front_boxes(scene, model, table_from_cam, boxes, cls, confs, fvotes, max_levels, iou_stop, timings,
                      refine, use_size_prior, probs=False) -> list[Detection]:
    """The recursion of ``detect_scene`` for a set of front boxes (k, 4) pixels with their
    classes, confidences and class votes (k, n_classes): one Detection per box, duplicates
    among them stopped between levels (not yet against other sets). ``probs``: the crop
    classifier's probabilities of these boxes when the caller has them (``detect_target``), else
    they are computed here."""
    if probs is False:
        probs = model.classify(scene.rgb, boxes, timings)
    if probs is not None:
        fvotes = fvotes + CLS_WEIGHT * probs
    cam_from_table = invert_rigid(table_from_cam)
    dets, state = [], []
    for b, c, s, fv in zip(boxes, cls, confs, fvotes, strict=True):
        d = Detection(model.classes[int(c)], float(s), b)
        pts, cols = frustum_points(scene, b, table_from_cam)
        if len(pts) < 10:
            d.stop = f"its 2D box holds {len(pts)} valid depth points above the table (need 10)"
        else:
            state.append([d, pts, cols, None, fv.copy()])
        dets.append(d)
    for level in range(1, max_levels + 1):
        active = [st for st in state if not st[0].stop]
        if not active:
            break
        views = []
        for st in active:
            _, _, v = level_views(st[1], st[2], table_from_cam, st[3])
            views.append(v)
        ok = [v is not None for v in views]
        tops = model.predict("top", [v["top"].image for v, k in zip(views, ok, strict=True) if k], CROSS_CONF, timings)
        sides = model.predict("side", [v["side"].image for v, k in zip(views, ok, strict=True) if k], CROSS_CONF, timings)
        j = 0
        for st, v, k in zip(active, views, ok, strict=True):
            d = st[0]
            d.levels = level
            if not k:
                d.stop = "no points left inside the previous level's box"
                continue
            it, is_ = pick_pair(tops[j], sides[j], v["top"].view, v["side"].view, d.front_box, scene.camera, cam_from_table)
            t_box, t_conf = (tops[j][0][it], float(tops[j][2][it])) if it >= 0 else (None, 0.0)
            s_box, s_conf = (sides[j][0][is_], float(sides[j][2][is_])) if is_ >= 0 else (None, 0.0)
            if t_box is None and len(tops[j][2]):
                t_box, _, t_conf = _best(tops[j])
            if s_box is None and len(sides[j][2]):
                s_box, _, s_conf = _best(sides[j])
            j += 1
            st[4] += view_votes(tops[j - 1], t_box, len(model.classes), obb=True)     # class votes
            st[4] += view_votes(sides[j - 1], s_box, len(model.classes), obb=False)
            if t_box is None or s_box is None:
                d.stop = f"no {'top' if t_box is None else 'side'} view detection at level {level}"
                continue
            box = lift_box(t_box, s_box, v["top"].view, v["side"].view, table_snap_m=TABLE_SNAP_M)
            d.view_conf[f"L{level}"] = {"top": t_conf, "side": s_conf}
            prev = st[3]
            st[3] = box
            d.box_table = box
            if prev is not None:
                iou = box_iou_3d(([prev.center], [prev.size], [prev.R]), ([box.center], [box.size], [box.R]))[0, 0]
                if iou > iou_stop:
                    d.stop = "converged"
        for st in active:
            if not st[0].stop and st[0].levels >= max_levels:
                st[0].stop = "max_levels"
        if level < max_levels:                        # duplicates stop before the next level
            live = [st for st in active if not st[0].stop and st[3] is not None]
            pos = {id(d): i for i, d in enumerate(dets)}       # by identity: Detection holds arrays
            suppress_duplicates(dets, among=[pos[id(st[0])] for st in live])
            for st in live:
                if st[0].box_table is None:
                    st[3] = None
    for d, pts, _, box, votes in state:
        if box is not None and refine:
            box = refine_with_points(box, pts)
        # the class is the one with the most confidence summed over the front view and every
        # level's top and side views (the cross views see shape, the front view colour), weighed
        # by how well the box's metric size fits each class's training sizes
        prior = model.size_prior if use_size_prior else {}
        d.category = voted_class(model, votes, box.size if box is not None else None, prior)
        d.votes = np.asarray(votes, float).copy()
        if box is not None:
            d.box_table = box
            keep = points_in_boxes(pts, [box.center], [box.size], [box.R], margin=0.005)[:, 0]
            d.points_table = pts[keep]
            if d.stop not in ("converged", "max_levels"):
                d.stop = d.stop or "max_levels"
    for d in dets:                                    # a failed later level keeps the last good box
        if d.box_table is None and not d.stop:
            d.stop = "not lifted"
    return no_box_without_points(dets, "lifting")


#: 3D boxes overlapping a more confident detection by more than this IoU are the same object
NMS_IOU_3D = 0.25
#: ... and so is a detection of the same class whose points lie at least this share inside a more
#: confident one's box (grown by ``NMS_POINT_MARGIN_M``): a thin object lifted twice at two yaws
#: overlaps itself by a small IoU (a pen's two boxes on seed 101: 0.2; its grasps then all
#: failed Eq. 5 and box collision against its own twin; top-5 M x beta 0.533 -> 0.540)
NMS_POINT_SHARE = 0.8
NMS_POINT_MARGIN_M = 0.005


def suppress_duplicates(dets: list[Detection], iou_thr: float = NMS_IOU_3D,
                        among: list[int] | None = None) -> list[Detection]:
    """3D non-maximum suppression: a lifted box (table frame) that overlaps a more confident
    lifted box by more than ``iou_thr``, or of the same class with ``NMS_POINT_SHARE`` of its
    points (``points_table``, where it has them) inside that box, loses its box (kept in the
    list, ``stop`` says which detection it duplicates), so one object does not crowd out its own
    grasps through Eq. 5.
    ``among``: only these indices of ``dets`` take part (``detect_scene`` uses it between levels,
    so a duplicate stops before it costs the next level's crops)."""
    idx = range(len(dets)) if among is None else among
    lifted = [i for i in idx if dets[i].box_table is not None]
    if len(lifted) < 2:
        return dets
    from goalgrasp_data.geometry.box3d import stack_boxes

    order = sorted(lifted, key=lambda i: -dets[i].confidence)
    boxes = stack_boxes([dets[i].box_table for i in order])
    iou = box_iou_3d(boxes, boxes)
    # share[a, b]: of detection a's points, the share inside b's box, where a and b are one class
    share = np.zeros_like(iou)
    cats = np.array([dets[i].category for i in order])
    for a, i in enumerate(order):
        same = np.flatnonzero((cats == cats[a]) & (np.arange(len(order)) != a))
        P = dets[i].points_table
        if len(same) and P is not None and len(P):
            share[a, same] = points_in_boxes(P, boxes[0][same], boxes[1][same], boxes[2][same],
                                             margin=NMS_POINT_MARGIN_M).mean(axis=0)
    kept: list[int] = []
    for a, i in enumerate(order):
        dup = next((b for b in kept if iou[a, b] > iou_thr or share[a, b] >= NMS_POINT_SHARE), None)
        if dup is None:
            kept.append(a)
        else:
            dets[i].stop = (f"duplicate of detection {order[dup] + 1} (3D IoU {iou[a, dup]:.2f}, "
                            f"{share[a, dup]:.0%} of its points in that box)")
            dets[i].box_table = None
            dets[i].points_table = None
    return dets


def suppress_explained(dets: list[Detection], share: float = NMS_POINT_SHARE,
                       margin_m: float = NMS_POINT_MARGIN_M) -> list[Detection]:
    """Cross-class duplicates by points: a lifted detection whose points (``points_table``, table
    frame) lie at least ``share`` inside the union of the more confident kept boxes (any class,
    grown by ``margin_m`` metres) explains nothing those boxes do not, and loses its box (kept in
    the list, ``stop`` says why). ``detect_scene`` runs it on the final boxes: a small box lifted
    over a pen and the edge of its neighbour overlaps neither by a 3D IoU NMS would see, and
    its box failed every grasp of the pen through Eq. 5 (seed 101 scene 36; on seeds 101 / 202
    every detection this rule drops matches no object a more confident box had not already)."""
    lifted = sorted((i for i, d in enumerate(dets) if d.box_table is not None), key=lambda i: -dets[i].confidence)
    if len(lifted) < 2:
        return dets
    from goalgrasp_data.geometry.box3d import stack_boxes

    C, S, R = stack_boxes([dets[i].box_table for i in lifted])
    kept: list[int] = [0]
    for a in range(1, len(lifted)):                  # per detection; its points are one call
        P = dets[lifted[a]].points_table
        if P is not None and len(P):
            k = np.asarray(kept)
            inside = points_in_boxes(P, C[k], S[k], R[k], margin=margin_m).any(axis=1).mean()
            if inside >= share:
                d = dets[lifted[a]]
                d.stop = f"explained by more confident boxes ({inside:.0%} of its points inside them)"
                d.box_table, d.points_table = None, None
                continue
        kept.append(a)
    return dets


def detections_to_json(dets: list[Detection], table_from_cam: np.ndarray) -> dict:
    """JSON of detections (``schemas/boxes/README.md``): boxes in the table and camera frames
    (metres), class, confidence, source, how far to trust each box (``boxed_by``, ``support``,
    ``n_points``) and why a detection has no box."""
    cam_from_table = invert_rigid(table_from_cam)
    objs = []
    for i, d in enumerate(dets):
        o = {"id": i + 1, "category": d.category, "confidence": d.confidence, "front_box_px": d.front_box.tolist(),
             "levels": d.levels, "stop": d.stop, "view_conf": d.view_conf, "source": d.source}
        if d.box_table is not None:
            o["box_table"] = d.box_table.to_dict()
            o["box_cam"] = d.box_table.transformed(cam_from_table).to_dict()
            o["n_points"] = int(len(d.points_table)) if d.points_table is not None else 0
            o["boxed_by"] = "points" if d.source == "blob" else "network"
            o["support"] = None if d.support is None else round(float(d.support), 4)
        objs.append(o)
    return {"schema_version": "1.0.0", "frame_note": "box_table: table frame (z up); box_cam: OpenCV camera frame; metres",
            "table_from_cam": np.asarray(table_from_cam).tolist(), "objects": objs}
