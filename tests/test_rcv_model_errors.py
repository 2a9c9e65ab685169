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
