"""Bad model folders give clear errors before anything is loaded."""

import json
import shutil

import pytest

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.rcv.detect import DEFAULT_MODEL, RCVModel


def folder(tmp_path, views, classes=("mug",), files=None):
    """A model folder in the tensors-only format with the shipped weights of ``files`` views."""
    shipped = json.loads((DEFAULT_MODEL / "manifest.json").read_text())
    for v in files if files is not None else views:
        shutil.copyfile(DEFAULT_MODEL / f"{v}.npz", tmp_path / f"{v}.npz")
    m = {"views": list(views), "classes": list(classes), "weights_format": shipped["weights_format"],
         "weights": {v: shipped["weights"][v] for v in views}}
    (tmp_path / "manifest.json").write_text(json.dumps(m))


def test_not_a_model_folder(tmp_path):
    with pytest.raises(ConfigError, match="not an RCV model folder"):
        RCVModel(tmp_path)


def test_missing_view(tmp_path):
    folder(tmp_path, ["front", "top"])
    with pytest.raises(ConfigError, match=r"lacks the \['side'\] view"):
        RCVModel(tmp_path)
    folder(tmp_path, ["front", "top", "side"], files=["front", "top"])
    (tmp_path / "side.npz").unlink(missing_ok=True)
    with pytest.raises(ConfigError, match=r"lacks the \['side'\] view\(s\) \(\['side.npz'\] missing\)"):
        RCVModel(tmp_path)


def test_listed_classifier_missing(tmp_path):
    folder(tmp_path, ["front", "top", "side", "classify"], files=["front", "top", "side"])
    with pytest.raises(ConfigError, match="classify.npz is missing"):
        RCVModel(tmp_path)
    folder(tmp_path, ["front", "top", "side"])
    m = RCVModel(tmp_path)                    # a model without the classifier: the detectors vote alone
    assert not m.has_classifier and m.classify(None, [[0, 0, 1, 1]]) is None


def test_classes_not_in_catalogue(tmp_path, catalogue):
    folder(tmp_path, ["front", "top", "side"], classes=["mug", "teapot"])
    m = RCVModel(tmp_path)
    with pytest.raises(ConfigError, match=r"\['teapot'\] are not in the catalogue"):
        m.check_classes(catalogue.names())


def test_duplicates_are_suppressed_in_3d():
    import numpy as np

    from goalgrasp_data.geometry import Box3D
    from goalgrasp_data.rcv.detect import Detection, suppress_duplicates

    a = Detection("mug", 0.9, np.zeros(4), Box3D([0, 0, 0.04], [0.1, 0.08, 0.08], np.eye(3)), np.zeros((5, 3)))
    b = Detection("tape", 0.5, np.zeros(4), Box3D([0.01, 0, 0.04], [0.1, 0.08, 0.08], np.eye(3)), np.zeros((5, 3)))
    c = Detection("apple", 0.4, np.zeros(4), Box3D([0.3, 0, 0.04], [0.07, 0.07, 0.07], np.eye(3)), np.zeros((5, 3)))
    out = suppress_duplicates([b, a, c])
    assert out[1].box_table is not None and out[2].box_table is not None      # the mug and the apple stay
    assert out[0].box_table is None and "duplicate of detection 2" in out[0].stop


def test_a_box_lifted_over_a_pen_and_its_neighbour_is_explained_and_suppressed():
    """Seed 101 scene 36: a false small box lifted across a pen and the edge of the real small box
    beside it overlaps neither by a 3D IoU NMS sees; its points all lie inside the two more
    confident boxes, so it loses its box. An object beside them (its points outside) keeps its box,
    and so does the more confident pen when a weaker box holds its points."""
    import numpy as np

    from goalgrasp_data.geometry import Box3D, box_iou_3d
    from goalgrasp_data.geometry.box3d import stack_boxes
    from goalgrasp_data.rcv.detect import Detection, suppress_duplicates, suppress_explained

    rng = np.random.default_rng(1)
    pen_pts = np.c_[rng.uniform(-0.08, 0.08, 300), rng.uniform(-0.005, 0.005, 300), rng.uniform(0.001, 0.011, 300)]
    box_pts = np.c_[rng.uniform(-0.06, 0.06, 600), rng.uniform(0.02, 0.11, 600), rng.uniform(0.0, 0.03, 600)]
    pen = Box3D([0, 0, 0.006], [0.162, 0.012, 0.012], np.eye(3))
    small_box = Box3D([0, 0.065, 0.015], [0.125, 0.09, 0.031], np.eye(3))
    false_box = Box3D([0.02, 0.02, 0.016], [0.088, 0.075, 0.032], np.eye(3))
    false_pts = np.r_[pen_pts[np.abs(pen_pts[:, 0] - 0.02) < 0.04], box_pts[box_pts[:, 1] < 0.055]]
    apple_pts = rng.normal([0.2, 0.0, 0.035], 0.01, (200, 3))
    iou = box_iou_3d(stack_boxes([false_box]), stack_boxes([pen, small_box]))[0]
    assert iou.max() < 0.25                                          # the IoU NMS keeps it

    def dets():
        return [Detection("small_box", 0.53, np.zeros(4), small_box, box_pts),
                Detection("pen", 0.40, np.zeros(4), pen, pen_pts),
                Detection("small_box", 0.27, np.zeros(4), false_box, false_pts),
                Detection("apple", 0.2, np.zeros(4), Box3D([0.2, 0, 0.035], [0.07, 0.07, 0.07], np.eye(3)), apple_pts)]

    assert all(d.box_table is not None for d in suppress_duplicates(dets()))
    out = suppress_explained(dets())
    assert [d.box_table is None for d in out] == [False, False, True, False]
    assert out[2].stop.startswith("explained by more confident boxes (100%")
    # the weaker box never takes the stronger one's box: the pen, now less confident, stays
    d = dets()
    d[1].confidence, d[2].confidence = 0.1, 0.45
    out = suppress_explained(d)
    assert out[1].box_table is not None and out[2].box_table is not None


def test_a_thin_object_lifted_twice_at_two_yaws_is_suppressed_by_its_points():
    """A pen's two lifted boxes at perpendicular yaws overlap by a small 3D IoU, but the weaker
    one's points all lie in the stronger one's box: same class -> suppressed; another class with
    the same points keeps its box (a small box on a large one is two objects)."""
    import numpy as np

    from goalgrasp_data.geometry import Box3D, box_iou_3d
    from goalgrasp_data.geometry.box3d import stack_boxes
    from goalgrasp_data.rcv.detect import Detection, suppress_duplicates

    rng = np.random.default_rng(0)
    pen_pts = np.c_[rng.uniform(-0.07, 0.07, 200), rng.uniform(-0.004, 0.004, 200), rng.uniform(0.001, 0.011, 200)]
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    strong = Box3D([0, 0, 0.006], [0.15, 0.012, 0.012], np.eye(3))
    weak_box = Box3D([0.0, 0, 0.006], [0.15, 0.03, 0.012], Rz)      # long side across the pen
    iou = box_iou_3d(stack_boxes([strong]), stack_boxes([weak_box]))[0, 0]
    assert iou < 0.25                                                 # the IoU test alone misses it
    for cls, suppressed in (("pen", True), ("screwdriver", False)):
        a = Detection("pen", 0.9, np.zeros(4), strong, pen_pts)
        b = Detection(cls, 0.6, np.zeros(4), weak_box, pen_pts[np.abs(pen_pts[:, 0]) < 0.015])
        out = suppress_duplicates([a, b])
        assert out[0].box_table is not None
        assert (out[1].box_table is None) == suppressed, cls
        if suppressed:
            assert "100% of its points in that box" in out[1].stop
