"""Pure geometry for drawing: gripper wireframes, box quaternions, colour maps. No rerun here.

Frames: everything is drawn in the table frame ("world" of a recording), metres.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.geometry.box3d import box_corners
from goalgrasp_data.grasp.gripper import GripperSpec, gripper_boxes

#: a path over a box's 8 corners (CORNER_SIGNS order: 0-3 bottom ring, k+4 above k) that
#: traces all 12 edges in one strip
BOX_PATH = np.array([0, 1, 2, 3, 0, 4, 5, 1, 5, 6, 2, 6, 7, 3, 7, 4])
STEM_M = 0.04            # approach stem drawn behind the palm


def gripper_wireframes(table_from_grasp: np.ndarray, width: np.ndarray, depth: np.ndarray,
                       gripper: GripperSpec) -> np.ndarray:
    """Line strips of the gripper at each grasp: (n, 4, 16, 3) float32, table frame, metres.

    table_from_grasp : (n, 4, 4) grasp poses (X approach, Y closing, Z = X x Y), metres.
    width, depth : (n,) metres. Strips per grasp: left finger, right finger, palm (each box's 12
    edges, ``gripper_boxes`` geometry at that width and depth) and the approach stem (a line of
    ``STEM_M`` behind the palm, padded to 16 points by repeating its end).
    """
    P = np.asarray(table_from_grasp, np.float64).reshape(-1, 4, 4)
    n = len(P)
    if n == 0:
        return np.zeros((0, 4, 16, 3), np.float32)
    c_loc, s_loc = gripper_boxes(width, depth, gripper)                    # (n, 3, 3) grasp frame
    R, T = P[:, :3, :3], P[:, :3, 3]
    centers = T[:, None] + np.einsum("nij,nkj->nki", R, c_loc)
    Rs = np.repeat(R[:, None], 3, axis=1)
    corners = box_corners(centers.reshape(-1, 3), s_loc.reshape(-1, 3), Rs.reshape(-1, 3, 3))
    boxes = corners.reshape(n, 3, 8, 3)[:, :, BOX_PATH]                     # (n, 3, 16, 3)
    back = np.asarray(depth, float) - gripper.finger_length_m - gripper.palm_depth_m
    a = T + R[:, :, 0] * back[:, None]
    b = a - R[:, :, 0] * STEM_M
    stem = np.concatenate([a[:, None], np.repeat(b[:, None], 15, axis=1)], axis=1)
    return np.concatenate([boxes, stem[:, None]], axis=1).astype(np.float32)


def quaternions_xyzw(R: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions [x, y, z, w] of rotation matrices (n, 3, 3)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, float).reshape(-1, 3, 3)
    if len(R) == 0:
        return np.zeros((0, 4))
    return Rotation.from_matrix(R).as_quat()


def score_colours(score: np.ndarray, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    """(n, 3) uint8 viridis colours of scores mapped from [lo, hi]."""
    from matplotlib import colormaps

    s = np.clip((np.asarray(score, float) - lo) / max(hi - lo, 1e-9), 0, 1)
    return (colormaps["viridis"](s)[:, :3] * 255).astype(np.uint8)


def first_bit(bits: np.ndarray) -> np.ndarray:
    """The lowest set bit of each value (0 where none): which filter rejected a candidate first."""
    b = np.asarray(bits, np.int64)
    return np.where(b > 0, b & -b, 0)
