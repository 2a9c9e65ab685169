"""An RCV model folder (``manifest.json`` and tensors-only weights, ``rcv.weights``) and its
networks, loaded lazily on ONNX Runtime (``rcv.runtime``): what ``rcv.detect``'s network stage
runs. Importing this module loads no network framework.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.rcv.passes.round import _default_catalogue, _round_kinds, _shape_classes
from goalgrasp_data.rcv.yolo_env import VIEWS

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "rcv_default"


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
