"""Contact sheet of synthetic scenes: RGB, depth and instance mask, two scenes per scene type.

Run: .venv/bin/python docs/figures/contact_sheet.py  ->  docs/img/contact_sheet.png
The scenes are written with the real CLI code path (run_synth) into a temporary folder and read
back with read_capture, so the sheet shows exactly what `gg-data synth` writes.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from goalgrasp_data.scene.capture_io import read_capture  # noqa: E402
from goalgrasp_data.synth.runner import run_synth  # noqa: E402


def main(out=ROOT / "docs" / "img" / "contact_sheet.png"):
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mix in ("single", "multi", "occluded"):
            run_synth(Path(tmp) / mix, 2, seed=2026, mix=((mix, 1.0),), progress=False)
            rows += [read_capture(Path(tmp) / mix / f"scene_{i:06d}") for i in range(2)]
    fig, axes = plt.subplots(len(rows), 3, figsize=(11, 3.2 * len(rows)))
    rng = np.random.default_rng(0)
    palette = rng.uniform(0.2, 1.0, (64, 3))
    palette[0] = 0.1
    for r, sc in enumerate(rows):
        gt = sc.gt
        axes[r, 0].imshow(sc.rgb)
        d = np.where(sc.depth > 0, sc.depth, np.nan)
        cmap = plt.get_cmap("viridis").copy()
        cmap.set_bad("black")
        im = axes[r, 1].imshow(d, cmap=cmap)
        fig.colorbar(im, ax=axes[r, 1], fraction=0.04, label="z-depth (m)")
        axes[r, 2].imshow(palette[sc.instance_mask % 64])
        cats = ", ".join(f"{o.object_id}:{o.category} {o.visible_fraction:.2f}" for o in gt.objects)
        axes[r, 0].set_title(f"{gt.mix} (seed {gt.seed}, scene {gt.index})", fontsize=9)
        axes[r, 1].set_title("depth, noise model on (black = no reading)", fontsize=9)
        axes[r, 2].set_title("instance mask; id:category visible fraction", fontsize=9)
        axes[r, 2].set_xlabel(cats, fontsize=7, wrap=True)
        for a in axes[r]:
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
