"""Regenerate docs/img/synth_room_<kind>.png: one small scene of each room kind (synth.rooms),
its colour image beside its depth (the sensor's depth model on; black = no reading).

    .venv/bin/python docs/figures/synth_rooms.py
"""

from pathlib import Path

import cv2
import numpy as np

from goalgrasp_data.synth.catalogue import load_catalogue
from goalgrasp_data.synth.compose import SynthConfig, make_scene
from goalgrasp_data.synth.rooms import KINDS, DepthNoise, RoomConfig

OUT = Path(__file__).resolve().parents[1] / "img"


def depth_picture(d: np.ndarray) -> np.ndarray:
    d = np.nan_to_num(d)
    v = d > 0
    lo, hi = np.percentile(d[v], [1, 99])
    g = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
    pic = cv2.applyColorMap((255 * (1 - g)).astype(np.uint8), cv2.COLORMAP_TURBO)
    pic[~v] = 0
    return pic


def main():
    cat = load_catalogue()
    for kind in KINDS:
        cfg = SynthConfig(width=320, height=288, fx=252.0, fy=252.0, cx=159.5, cy=143.5, multi_objects=(2, 3),
                          mix=(("multi", 1.0),), room=RoomConfig(kinds=((kind, 1.0),), depth_noise=DepthNoise()))
        scene, _ = make_scene(cat, cfg, 5, 0)
        img = np.concatenate([scene.rgb[..., ::-1], depth_picture(scene.depth)], axis=1)
        cv2.imwrite(str(OUT / f"synth_room_{kind}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(OUT / f"synth_room_{kind}.png")


if __name__ == "__main__":
    main()
