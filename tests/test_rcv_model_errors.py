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


def test_classes_not_in_catalogue(tmp_path, catalogue):
    (tmp_path / "manifest.json").write_text(json.dumps({"views": ["front", "top", "side"], "classes": ["mug", "teapot"]}))
    for v in ("front", "top", "side"):
        (tmp_path / f"{v}.pt").write_bytes(b"x")
    m = RCVModel(tmp_path)
    with pytest.raises(ConfigError, match=r"\['teapot'\] are not in the catalogue"):
        m.check_classes(catalogue.names())
