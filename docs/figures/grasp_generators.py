"""One panel per shape class: a catalogue object's mesh, its box and a sample of the grasps our
generator gives, drawn as parallel-jaw grippers. Run: .venv/bin/python docs/figures/grasp_generators.py
-> docs/img/grasp_generators.png. Everything drawn comes from the package's code.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from goalgrasp_data.geometry.box3d import EDGES, box_corners, yaw_box_from_points  # noqa: E402
from goalgrasp_data.geometry.transforms import transform_points  # noqa: E402
from goalgrasp_data.grasp import GraspConfig, GripperSpec, ShapeInput, default_registry  # noqa: E402
from goalgrasp_data.synth.catalogue import load_catalogue  # noqa: E402
from goalgrasp_data.synth.templates import template  # noqa: E402

PANELS = [("large_box", "box (Alg. 1)"), ("apple", "sphere"), ("grapefruit", "sphere, fingertip (pads mu 3)"),
          ("small_cylinder", "cylinder"), ("mug", "container"), ("bowl", "container, rim"),
          ("banana", "curved"), ("pen", "tool"), ("tape", "ring")]


def draw_grippers(ax, g, gripper, n, rng):
    idx = rng.choice(len(g), size=min(n, len(g)), replace=False)
    for i in idx:
        X, Y = g.R[i, :, 0], g.R[i, :, 1]
        T, w, d = g.T[i], g.width[i], g.depth[i]
        tip_l, tip_r = T + d * X + 0.5 * w * Y, T + d * X - 0.5 * w * Y
        base_l, base_r = tip_l - gripper.finger_length_m * X, tip_r - gripper.finger_length_m * X
        mid = 0.5 * (base_l + base_r)
        pts = np.array([tip_l, base_l, base_r, tip_r])
        ax.plot(*pts.T, color="tab:red", lw=0.8)
        ax.plot(*np.array([mid, mid - 0.02 * X]).T, color="tab:red", lw=0.8)
        ax.scatter(*T, color="k", s=3)


def main(out=ROOT / "docs" / "img" / "grasp_generators.png"):
    cat = load_catalogue()
    reg = default_registry()
    gripper, cfg = GripperSpec(), GraspConfig()
    rng = np.random.default_rng(0)
    fig = plt.figure(figsize=(13, 13))
    for k, (name, title) in enumerate(PANELS):
        c = cat[name]
        tpl = template(c, 1)
        rest = tpl.rest_from_obj[int(np.argmax(tpl.rest_probs))]
        verts = transform_points(rest, tpl.mesh.vertices)            # resting on z = 0, table frame
        box = yaw_box_from_points(verts, z_min=0.0)
        # a grapefruit's fingertip grasps hold only with grippy pads (fingertip_max_mu; at the default
        # 0.4 its candidates are centre grasps as wide as the ball, which Eq. 4 rejects)
        c_cfg = dataclasses.replace(cfg, fingertip_max_mu=3.0) if name == "grapefruit" else cfg
        g = reg[c.shape_class](ShapeInput(box.size, None, name, c.grasp or {}), gripper, c_cfg, rng)
        g = g.transformed(box.frame_from_obj, "table")
        ax = fig.add_subplot(3, 3, k + 1, projection="3d")
        sub = verts[rng.choice(len(verts), min(1500, len(verts)), replace=False)]
        ax.scatter(*sub.T, s=0.5, color="tab:blue", alpha=0.35)
        cor = box_corners(box.center[None], box.size[None], box.R[None])[0]
        for a, b in EDGES:
            ax.plot(*cor[[a, b]].T, color="0.4", lw=0.6)
        draw_grippers(ax, g, gripper, 28, rng)
        lim = 0.6 * max(box.size.max(), 0.1)
        ctr = box.center
        ax.set_xlim(ctr[0] - lim, ctr[0] + lim)
        ax.set_ylim(ctr[1] - lim, ctr[1] + lim)
        ax.set_zlim(0, 2 * lim)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=25, azim=-60)
        ax.set_title(f"{name}: {title}\n{len(g)} candidates (28 drawn)", fontsize=9)
        ax.tick_params(labelsize=5)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
