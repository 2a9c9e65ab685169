"""Bad model folders give clear errors before anything is loaded."""

import json

import pytest

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.rcv.detect import RCVModel


def test_not_a_model_folder(tmp_path):
    with pytest.raises(ConfigError, match="not an RCV model folder"):
        RCVModel(tmp_path)


def test_missing_view(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps({"views": ["front", "top", "side"], "classes": ["mug"]}))
    (tmp_path / "front.pt").write_bytes(b"x")
    (tmp_path / "top.pt").write_bytes(b"x")
    with pytest.raises(ConfigError, match=r"lacks the \['side'\] view"):
        RCVModel(tmp_path)


def test_listed_classifier_missing(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps({"views": ["front", "top", "side", "classify"], "classes": ["mug"]}))
    for v in ("front", "top", "side"):
        (tmp_path / f"{v}.pt").write_bytes(b"x")
    with pytest.raises(ConfigError, match="classify.pt is missing"):
        RCVModel(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"views": ["front", "top", "side"], "classes": ["mug"]}))
    m = RCVModel(tmp_path)                    # a model without the classifier: the detectors vote alone
    assert not m.has_classifier and m.classify(None, [[0, 0, 1, 1]]) is None


def test_classes_not_in_catalogue(tmp_path, catalogue):
    (tmp_path / "manifest.json").write_text(json.dumps({"views": ["front", "top", "side"], "classes": ["mug", "teapot"]}))
    for v in ("front", "top", "side"):
        (tmp_path / f"{v}.pt").write_bytes(b"x")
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
