"""Config files are read with bounds and their errors say what is wrong (issue 16, findings 4
and 6): YAML bombs and oversized documents fail fast, schema errors name the field and the rule,
and grasp.yaml type errors name the file and the field."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from goalgrasp_data.cli import main
from goalgrasp_data.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def billion_laughs(levels: int = 9) -> str:
    """``levels`` anchors of 9 aliases each: 9**levels strings from a few hundred bytes."""
    lines = ['l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def bomb_pipeline(tmp_path: Path) -> Path:
    """A valid-looking pipeline whose ``description`` is a 9-level billion laughs."""
    body = billion_laughs().replace("\n", "\n  ")
    p = tmp_path / "bomb.yaml"
    p.write_text("schema_version: '1.0'\nname: bomb\nseed: 0\nsource: {kind: synth, scenes: 1}\n"
                 f"description:\n  {body}\n")
    return p


def run_cli(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "import sys; from goalgrasp_data.cli import main; sys.exit(main())",
                           *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_yaml_bomb_in_a_pipeline_fails_fast(tmp_path):
    """The issue's probe ran 300 s at 650 MB in the schema check; now the loader refuses it before
    building any value. The timeout is the test (generous for a loaded CI machine, far below 300 s)."""
    p = bomb_pipeline(tmp_path)
    assert len(p.read_bytes()) < 1000
    r = run_cli(["build-dataset", "--pipeline", str(p), "--out", str(tmp_path / "ds")], timeout=90)
    assert r.returncode == 2, r.stderr[-2000:]
    assert str(p) in r.stderr and "aliases" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "ds").exists() or not any((tmp_path / "ds").rglob("*.h5"))


LOADER_CALLS = {
    "catalogue": "from goalgrasp_data.synth.catalogue import load_catalogue as f; f(P)",
    "grasp.yaml": "from goalgrasp_data.grasp.io import load_grasp_config as f; f(P)",
    "gripper yaml": "from goalgrasp_data.grasp.gripper import GripperSpec; GripperSpec.from_yaml(P)",
    "label keys": "from goalgrasp_data.label.app import load_keys as f; f(P)",
    "YOLO data.yaml": ("from goalgrasp_data.label.interchange import parse_yolo as f; "
                       "f({'data.yaml': open(P).read()}, ['mug'], {})"),
    "rcv recipe": ("from goalgrasp_data.rcv.train import train_from_recipe as f; "
                   "f(P, P + '.model', P + '.work')"),
}


@pytest.mark.parametrize("site", sorted(LOADER_CALLS))
def test_every_yaml_load_site_refuses_a_bomb(tmp_path, site):
    p = tmp_path / "bomb.yaml"
    p.write_text(billion_laughs())
    code = (f"P = {str(p)!r}\nfrom goalgrasp_data.errors import GGDataError\ntry:\n    {LOADER_CALLS[site]}\n"
            "except GGDataError as e:\n    print('REFUSED', e)\nelse:\n    print('ACCEPTED')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=90, cwd=ROOT)
    assert r.stdout.startswith("REFUSED") and "aliases" in r.stdout, (r.stdout, r.stderr[-1500:])


def test_aliases_within_bounds_still_work(tmp_path):
    from goalgrasp_data.config_io import load_yaml_text
    from goalgrasp_data.dataset.pipeline import load_pipeline

    p = tmp_path / "ok.yaml"
    p.write_text("schema_version: '1.0'\nname: ok\nseed: 0\nsource: &src {kind: synth, scenes: 2}\n"
                 "description: &d shared text\nsplits: {novel_categories: [*d]}\n")
    assert load_pipeline(p).raw["splits"]["novel_categories"] == ["shared text"]
    assert load_yaml_text(billion_laughs(4)) is not None              # 9**4 = 6561 strings: fine
    with pytest.raises(ConfigError, match="contains it"):
        load_yaml_text("a: &a [1, *a]\n", "rec.yaml")
    with pytest.raises(ConfigError, match="nested more than"):
        load_yaml_text("[" * 200 + "]" * 200, "deep.yaml")
    with pytest.raises(ConfigError, match="could not determine a constructor"):   # the safe loader: no objects
        load_yaml_text("!!python/object/apply:os.system ['true']\n", "tag.yaml")


def test_document_size_is_capped(tmp_path):
    from goalgrasp_data.config_io import MAX_YAML_BYTES
    from goalgrasp_data.dataset.pipeline import load_pipeline

    p = tmp_path / "big.yaml"
    p.write_text("schema_version: '1.0'\nname: big\nseed: 0\nsource: {kind: synth, scenes: 1}\n"
                 f"description: {'x' * (MAX_YAML_BYTES + 10)}\n")
    with pytest.raises(ConfigError, match=r"big.yaml: \d+ bytes, more than a YAML file may be"):
        load_pipeline(p)


def test_deep_json_is_a_clear_error(tmp_path):
    from goalgrasp_data.errors import CaptureError
    from goalgrasp_data.rcv.labels import read_labels_json

    p = tmp_path / "labels.json"
    p.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CaptureError, match="labels.json: nested"):
        read_labels_json(p)


PIPE = "schema_version: '1.0'\nname: x\nseed: 0\nsource: {kind: synth, scenes: %s%s}\n"


@pytest.mark.parametrize(("scenes", "extra", "field", "rule"), [
    ("-1", "", "source/scenes", "less than the minimum of 1"),
    ("2.5", "", "source/scenes", "2.5 is not of type 'integer'"),
    ("true", "", "source/scenes", "True is not of type 'integer'"),
    ("3", ", multi_objects: [4, 0]", "source/multi_objects/1", "0 is less than the minimum of 1"),
    ("3", ", mix: {single: 1, triple: 2}", "source/mix", "unknown keys ['triple']"),
])
def test_schema_errors_name_the_field_and_the_rule(tmp_path, scenes, extra, field, rule):
    from goalgrasp_data.dataset.pipeline import load_pipeline

    p = tmp_path / "p.yaml"
    p.write_text(PIPE % (scenes, extra))
    with pytest.raises(ConfigError) as e:
        load_pipeline(p)
    msg = str(e.value)
    assert str(p) in msg and f"{field}: " in msg and rule in msg, msg
    assert "is not valid under any of the given schemas" not in msg


def test_schema_errors_for_an_unknown_kind_and_a_huge_value(tmp_path):
    from goalgrasp_data.dataset.pipeline import pipeline_from_dict

    base = {"schema_version": "1.0", "name": "x", "seed": 0}
    with pytest.raises(ConfigError, match=r"source: .*kind must be one of \['synth', 'captures'\]"):
        pipeline_from_dict({**base, "source": {"kind": "camera"}}, tmp_path)
    with pytest.raises(ConfigError) as e:                      # a huge bad value is shown cut short
        pipeline_from_dict({**base, "source": {"kind": "synth", "scenes": 1}, "description": ["x" * 10_000] * 100},
                           tmp_path)
    assert "description: " in str(e.value) and "not of type 'string'" in str(e.value) and len(str(e.value)) < 600


GRASP = (ROOT / "pipelines" / "grasp.yaml").read_text()


@pytest.mark.parametrize(("old", "new", "want"), [
    ("w_max_m: 0.080", 'w_max_m: "wide"', "gripper.w_max_m: 'wide' is not a number"),
    ("samples: 20 ", 'samples: "many" ', "grasp.samples: 'many' is not a whole number"),
    ("w_max_m: 0.080", "w_max_m: -0.05", "gripper: w_max_m must be in (0, stroke max 0.084], got -0.05"),
    ("samples: 20 ", "samples: 2.5 ", "grasp.samples: 2.5 is not a whole number"),
    ("stroke_m: [0.0, 0.084]", "stroke_m: [0.084]", "gripper.stroke_m: [0.084] is not a pair of numbers"),
    ("gripper_filters: true", "gripper_filters: yes please", "grasp.gripper_filters: 'yes please' is not true or false"),
])
def test_grasp_yaml_type_errors_name_the_file_and_field(tmp_path, old, new, want):
    assert old in GRASP
    cfg = tmp_path / "grasp.yaml"
    cfg.write_text(GRASP.replace(old, new))
    scene = tmp_path / "none"                       # the config is read before the scene
    scene.mkdir()
    res = CliRunner().invoke(main, ["grasps", str(scene), "--boxes", "gt", "--config", str(cfg),
                                    "--out", str(tmp_path / "g.npz")])
    assert res.exit_code == 2, res.output
    assert f"{cfg}: {want}" in res.output, res.output
