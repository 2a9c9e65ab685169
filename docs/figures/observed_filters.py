"""One synthetic scene's grasp candidates on RCV boxes (the shipped model), before and after the
observed-geometry checks, each candidate coloured by its FIRST failing filter (the lowest set bit
of ``filter_bits``; green = accepted). Left: the box-only filters (``scene_grasps`` with no
observation); right: the same plus ``observation_from_scene`` (depth points: ``observed_collision``,
``observed_empty``). Candidates are drawn as 2 cm segments along their approach, ending at the grasp
point, projected with the camera's intrinsics over the faded RGB image, with the RCV boxes' outlines.

The scene is scene 0 of ``run_synth(seed=101, mix=multi)`` (large_box, small_cylinder, cucumber,
lemon): 52 of its 251 box-accepted candidates are refused by the observed checks: 30 observed_empty,
all on the part of the large_box's RCV box that reaches past the object (too few points between
the pads), and 22 observed_collision (19 large_box, 3 small_cylinder). The scene is written to a
temporary folder. Run: .venv/bin/python docs/figures/observed_filters.py
-> docs/img/observed_filters.png (counts printed to stdout). Everything drawn comes from the
package's code.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from goalgrasp_data.geometry.box3d import EDGES, box_corners  # noqa: E402
from goalgrasp_data.geometry.pointcloud import project_points  # noqa: E402
from goalgrasp_data.geometry.transforms import invert_rigid  # noqa: E402
from goalgrasp_data.grasp import scene_grasps  # noqa: E402
from goalgrasp_data.grasp.io import load_grasp_config  # noqa: E402
from goalgrasp_data.grasp.observed import observation_from_scene  # noqa: E402
from goalgrasp_data.grasp.scene import FILTER_NAMES  # noqa: E402
from goalgrasp_data.grasp.sources import objects_from_scene  # noqa: E402
from goalgrasp_data.scene.capture_io import read_capture  # noqa: E402
from goalgrasp_data.synth.catalogue import load_catalogue  # noqa: E402
from goalgrasp_data.synth.runner import run_synth  # noqa: E402

SEED, SCENE = 101, 0
SEGMENT_M = 0.02                     # drawn length of each candidate's approach
COLOURS = {0: "#1a9641", 1: "#9ecae1", 2: "#bcbd22", 4: "#3182bd", 8: "#fd8d3c", 16: "#8c6d31",
           32: "#9467bd", 64: "#d7191c", 128: "#e7298a"}          # by bit; 0 = accepted
NAMES = {0: "accepted", **FILTER_NAMES}


def first_failing(bits: np.ndarray) -> np.ndarray:
    """(n,) the lowest set bit of each candidate's filter bits, 0 where none is set (accepted)."""
    b = np.asarray(bits, np.int64)
    return b & -b


def counts(first: np.ndarray) -> dict[int, int]:
    return {int(k): int((first == k).sum()) for k in np.unique(first)}


def draw(ax, scene, sg, first, objs, cam_from_table, keys, title):
    K = scene.camera.K
    ax.imshow(0.35 * scene.rgb.astype(float) / 255.0 + 0.65, interpolation="nearest")   # faded to white
    g = sg.grasps
    X = g.R[:, :, 0]
    uv_a, _ = project_points(g.T - SEGMENT_M * X, K)
    uv_b, _ = project_points(g.T, K)
    segs = np.stack([uv_a, uv_b], 1)                                     # (n, 2, 2)
    c = counts(first)
    # refused first (box filters under observed ones), accepted on top and thicker
    for k in sorted(keys, key=lambda k: (k == 0, k >= 64, k)):
        m = first == k
        if m.any():
            lw, alpha = (1.8, 1.0) if k == 0 else ((1.1, 0.95) if k >= 64 else (0.7, 0.7))
            ax.add_collection(LineCollection(segs[m], colors=COLOURS[k], linewidths=lw, alpha=alpha,
                                             zorder=3 + (k == 0) + (k >= 64)))
            ax.scatter(*uv_b[m].T, s=2.5 if k == 0 else 1.0, color=COLOURS[k], zorder=3 + (k == 0), lw=0)
    allc = []
    for o in objs:
        b = o.box_table.transformed(cam_from_table)
        cor, _ = project_points(box_corners(b.center[None], b.size[None], b.R[None])[0], K)
        allc.append(cor)
        ax.add_collection(LineCollection(cor[EDGES], colors="0.15", linewidths=0.7, zorder=2))
        top = cor[np.argmin(cor[:, 1])]
        ax.text(top[0], top[1] - 6, o.category, fontsize=8, ha="center", va="bottom", zorder=6,
                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8))
    pts = np.concatenate(allc + [uv_b])
    pts = pts[np.isfinite(pts).all(1)]
    lo, hi = pts.min(0) - 30, pts.max(0) + 30
    H, W = scene.rgb.shape[:2]
    ax.set_xlim(max(lo[0], -0.5), min(hi[0], W - 0.5))
    ax.set_ylim(min(hi[1], H - 0.5), max(lo[1], -0.5))
    ax.set_xticks([])
    ax.set_yticks([])
    handles = [Line2D([], [], color=COLOURS[k], lw=2.5 if k == 0 else 1.8, label=f"{NAMES[k]}: {c.get(k, 0)}")
               for k in keys]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=3, fontsize=8,
              frameon=False, title="first failing filter (candidates)", title_fontsize=8)
    ax.set_title(f"{title}\n{len(g)} candidates, {c.get(0, 0)} accepted", fontsize=10)


def small_png(path: Path) -> None:
    """Rewrite the PNG with a 256-colour palette (the faded photo makes a full-colour one large):
    the filters' colours exactly, the rest chosen by median cut."""
    from matplotlib.colors import to_rgb
    from PIL import Image

    img = Image.open(path).convert("RGB")
    fixed = [tuple(round(255 * v) for v in to_rgb(c)) for c in COLOURS.values()] + [(0, 0, 0), (255, 255, 255)]
    rest = img.quantize(256 - len(fixed), dither=Image.Dither.NONE).getpalette()[:3 * (256 - len(fixed))]
    pal = Image.new("P", (1, 1))
    pal.putpalette([v for c in fixed for v in c] + rest)
    img.quantize(palette=pal, dither=Image.Dither.NONE).save(path, optimize=True)


def main(out=ROOT / "docs" / "img" / "observed_filters.png"):
    gripper, cfg = load_grasp_config()
    catalogue = load_catalogue()
    with tempfile.TemporaryDirectory() as tmp:
        run_synth(tmp, SCENE + 1, seed=SEED, mix=(("multi", 1.0),), progress=False)
        scene = read_capture(Path(tmp) / f"scene_{SCENE:06d}")
    objs, table_from_cam, _ = objects_from_scene(scene, "rcv")
    cam_from_table = invert_rigid(table_from_cam)
    before = scene_grasps(objs, table_from_cam, catalogue, gripper, cfg)
    after = scene_grasps(objs, table_from_cam, catalogue, gripper, cfg,
                         observation=observation_from_scene(scene, table_from_cam))
    fb, fa = first_failing(before.grasps.extra["filter_bits"]), first_failing(after.grasps.extra["filter_bits"])
    assert len(fb) == len(fa), "the same candidates are expected before and after"
    keys = sorted(set(np.unique(fb).tolist()) | set(np.unique(fa).tolist()))
    print(f"scene {SCENE} of run_synth(seed={SEED}, mix=multi): "
          f"{', '.join(o.category for o in objs)} (RCV boxes)")
    for name, f in (("before (box-only filters)", fb), ("after (+ observed checks)", fa)):
        c = counts(f)
        print(f"{name}: {len(f)} candidates; " + ", ".join(f"{NAMES[k]} {c.get(k, 0)}" for k in keys))
    m = (fb == 0) & (fa != 0)
    r = counts(fa[m])
    print(f"accepted before, refused after: {int(m.sum())} of {int((fb == 0).sum())}; "
          + ", ".join(f"{NAMES[k]} {v}" for k, v in r.items()))
    oid = before.grasps.extra["object_id"]
    for o in objs:
        mo = m & (oid == o.object_id)
        if mo.any():
            print(f"  {o.category} (id {o.object_id}): "
                  + ", ".join(f"{NAMES[k]} {v}" for k, v in counts(fa[mo]).items()))
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.0), layout="constrained")
    draw(axes[0], scene, before, fb, objs, cam_from_table, keys, "before: box-only filters")
    draw(axes[1], scene, after, fa, objs, cam_from_table, keys,
         "after: + observed-geometry checks (depth points)")
    fig.suptitle(f"Grasp candidates on RCV boxes, synthetic scene {SCENE} (seed {SEED}), coloured by "
                 "first failing filter", fontsize=11)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight", pad_inches=0.08)
    small_png(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
