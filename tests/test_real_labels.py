"""The hand labels of the committed real captures (tests/data/real/*/labels.json, drawn in
``gg-data label``) and the real-capture recall evaluation (benchmarks/real_recall.py).

The labels: every capture has one, it passes the project's label validator against the shipped
catalogue and its image, and every object has a front box; objects with both levels lift to a
3D box standing on the support. The evaluation: on two captures, with the shipped model, its
counts agree with each other and with the boxes it reports (no recall is asserted: that is what
the benchmark measures)."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
REAL = ROOT / "tests" / "data" / "real"
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_recall  # noqa: E402

from goalgrasp_data.rcv.label_doc import check_labels_doc, read_regular_bytes  # noqa: E402
from goalgrasp_data.synth.catalogue import load_catalogue  # noqa: E402

CAPTURES = sorted(p.parent.name for p in REAL.glob("*/camera.json"))


def test_every_real_capture_has_labels():
    assert len(CAPTURES) == 17
    missing = [c for c in CAPTURES if not (REAL / c / "labels.json").is_file()]
    assert missing == []


@pytest.mark.parametrize("cid", CAPTURES)
def test_real_labels_validate(cid):
    classes = load_catalogue().names()
    doc = json.loads(read_regular_bytes(REAL / cid / "labels.json"))
    cam = json.loads((REAL / cid / "camera.json").read_text())
    assert check_labels_doc(doc, classes, cam["width"], cam["height"]) == []
    assert doc["objects"], f"{cid}: every real capture has at least one object on its support"
    assert doc["reviewed"] is True
    for o in doc["objects"]:
        u0, v0, u1, v1 = o["front"]
        assert 0 <= u0 < u1 <= cam["width"] and 0 <= v0 < v1 <= cam["height"]
        assert o["source"] == "human"
        if len(o.get("levels", [])) == 2:
            # the lifted box (table frame, metres) stands on the support: its bottom near z = 0
            b = o["box_table"]
            bottom = b["center"][2] - 0.5 * abs(np.asarray(b["R"])[2] @ np.asarray(b["size"]))
            assert abs(bottom) < 0.03, (cid, o["id"], bottom)


def test_label_helpers():
    a = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float)
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [100, 100, 110, 110]], float)
    iou = real_recall.iou_matrix(a, b)
    assert iou.shape == (2, 3)
    assert iou[0, 0] == pytest.approx(1.0) and iou[0, 1] == pytest.approx(50 / 150) and iou[1].max() == 0
    assert real_recall.greedy_match(iou, 0.5) == [(0, 0, 1.0)]
    s = real_recall.score_capture([{"category": "mug", "front": [0, 0, 10, 10]}, {"category": "bowl", "front": [20, 20, 30, 30]}],
                                  [{"category": "bowl", "front_box_px": [0, 0, 10, 10]},
                                   {"category": "mug", "front_box_px": [2, 2, 6, 6]},
                                   {"category": "mug", "front_box_px": [100, 100, 110, 110]}])
    assert (s["found"], s["right_class"], s["stray"], s["partial"]) == (1, 0, 1, 1)


@pytest.fixture(scope="module")
def two():
    return real_recall.evaluate(["6dof_sugar", "arc_parallel_1"])


def test_recall_evaluation_on_two_captures(two):
    res = two
    rows = res["captures"]
    assert [r["capture"] for r in rows] == ["6dof_sugar", "arc_parallel_1"]
    for r in rows:
        doc = json.loads((REAL / r["capture"] / "labels.json").read_text())
        assert r["labels"] == len(doc["objects"]) == len(r["label_objects"])
        assert r["boxes"] == len(r["box_objects"]) <= r["detections"]
        assert 0 <= r["right_class"] <= r["found"] <= min(r["labels"], r["boxes"])
        assert r["found"] + r["partial"] + r["stray"] == r["boxes"]
        assert 0 <= r["proj_found"] <= r["labels"]
        # every match is one label and one box at IoU >= 0.5, recomputed from what is reported
        pairs = r["found_pairs"]
        assert len(pairs) == r["found"]
        assert len({i for i, _, _ in pairs}) == len(pairs) == len({j for _, j, _ in pairs})
        for i, j, s in pairs:
            L = np.array([r["label_objects"][i]["front"]])
            D = np.array([r["box_objects"][j]["front_box_px"]])
            assert real_recall.iou_matrix(L, D)[0, 0] == pytest.approx(s, abs=2e-3)
            assert s >= res["iou"]
        # a stray box overlaps no label by the rule
        L = np.array([o["front"] for o in r["label_objects"]], float)
        for b in r["box_objects"]:
            assert b["best_iou"] == pytest.approx(real_recall.iou_matrix(L, np.array([b["front_box_px"]])).max(), abs=2e-3)
    t = res["total"]
    for k in ("labels", "boxes", "found", "right_class", "stray", "partial"):
        assert t[k] == sum(r[k] for r in rows)
    assert t["recall"] == pytest.approx(t["found"] / t["labels"])
    assert 0 <= t["stray_share"] <= 1
    text = real_recall.table(res)
    assert "6dof_sugar" in text and "total" in text and f"{t['found']}/{t['labels']}" in text
    json.dumps(res)                                  # the --json output is plain JSON
