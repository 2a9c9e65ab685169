"""The xArm7's and the xArm Gripper's outer envelope for the collision checks (``checks.py``).

Source: UFACTORY's xarm_ros (BSD-3-Clause, github.com/xArm-Developer/xarm_ros, commit
0b5118eb6bf664fc3891c14b203e6ecbd5095dca), ``xarm_description/meshes/xarm7/visual/link*.stl``
and ``meshes/gripper/xarm/*.stl``, in the link frames that MuJoCo Menagerie's
``ufactory_xarm7/xarm7.xml`` (Apache-2.0) and xarm_ros's URDF share. Only numbers derived
from the meshes are kept here (the meshes are not part of the project):

- **Arm**: each link mesh (its vertices and 30 000 surface samples) is covered by one to three
  capsules fitted to it (k-means split, principal axis, radius the farthest point), radius
  rounded up to the millimetre plus 2 mm; the capsules' ends are given in our DH frames
  (``model.joint_frames``; frame 0 the base, frame k moves with joints 1..k), through the
  constant transform between Menagerie's body ``link{k}`` and DH frame k (the base is
  Menagerie's ``link_base`` frame). Each capsule is then covered by a chain of spheres at most
  ``SPHERE_SPACING_M`` apart whose radius is ``sqrt(r^2 + (spacing / 2)^2)``: every point of
  the capsule lies in a sphere (no waist below the capsule's radius), at most 0.5 mm more.
- **Gripper**: the base (housing) and, per side, the outer knuckle, the inner knuckle and the
  finger are each their mesh's bounding box in its own frame, placed by the four-bar linkage
  at the opening angle that puts the pads' inner faces ``width / 2`` from the centre
  (Menagerie's joint positions; the pads, 30 x 4 x 19 mm, ``pad_box1/2``, lie in the finger's
  box). The real fingertip lies 162-175 mm from the flange (open to closed), 7-20 mm short of
  where the grasp stage's finger model puts it (``GripperSpec``: the tip at the grasp's depth,
  10 mm beyond the TCP); the envelope is the real hand.

Frames: the gripper's boxes are given in the grasp frame (X approach, Y closing, Z = X x Y;
metres); Menagerie's gripper frame (z approach, y closing) sits on the flange, our TCP
``TCP_OFFSET_M`` along z; the envelope is symmetric under the 180 degree roll between them.
"""

from __future__ import annotations

import numpy as np

from goalgrasp_data.xarm.model import PAD_CENTRE_M, TCP_OFFSET_M

#: (DH frame, end a (3,), end b (3,), radius) metres: capsules covering each link's mesh
#: (module docstring); frame 0 the base link, 1-7 the moving links (7 the flange)
LINK_CAPSULES = (
    (0, (-0.0272, 0.0002, 0.0213), (0.0022, 0.0003, 0.0187), 0.071),
    (0, (0.0025, 0.0011, 0.1224), (-0.0003, -0.0026, 0.1233), 0.073),
    (1, (-0.0003, 0.0525, 0.0028), (-0.0001, 0.0015, 0.0195), 0.080),
    (2, (-0.0288, 0.0932, -0.0113), (0.0442, 0.0931, -0.0126), 0.045),
    (2, (-0.0001, 0.0004, 0.1470), (0.0001, -0.0061, 0.1198), 0.064),
    (2, (-0.0004, 0.0830, 0.0930), (-0.0007, 0.0837, 0.0807), 0.074),
    (3, (-0.0023, 0.0094, -0.0440), (0.0019, 0.0002, 0.0358), 0.057),
    (3, (-0.0553, -0.0375, -0.0312), (-0.0516, -0.0722, -0.0027), 0.056),
    (4, (-0.0373, 0.0924, 0.0542), (-0.0748, 0.0847, 0.0018), 0.052),
    (4, (0.0007, 0.0085, 0.1151), (0.0036, 0.0427, 0.0845), 0.077),
    (5, (0.0005, -0.1486, 0.0004), (-0.0021, -0.1135, -0.0473), 0.052),
    (5, (-0.0009, 0.0022, -0.0381), (0.0007, -0.0493, -0.0687), 0.054),
    (6, (-0.0613, -0.0256, -0.0073), (-0.0772, -0.0266, 0.0008), 0.051),
    (6, (0.0008, -0.0001, 0.0408), (0.0051, 0.0017, -0.0025), 0.050),
    (7, (0.0004, 0.0022, -0.0127), (0.0001, -0.0120, -0.0130), 0.043),
)
#: the most the centres of neighbouring spheres on a capsule lie apart, metres (our choice)
SPHERE_SPACING_M = 0.015


def _spheres():
    frame, local, radius = [], [], []
    for k, a, b, r in LINK_CAPSULES:                     # 15 constants, once at import
        a, b = np.asarray(a), np.asarray(b)
        n = int(np.ceil(np.linalg.norm(b - a) / SPHERE_SPACING_M)) + 1
        t = np.linspace(0.0, 1.0, n)
        gap = np.linalg.norm(b - a) / max(n - 1, 1)
        frame += [k] * n
        local += list(a + t[:, None] * (b - a))
        radius += [np.sqrt(r * r + (gap / 2) ** 2)] * n
    return np.array(frame), np.array(local), np.array(radius)


#: the arm's spheres: DH frame (N,) int, centre in that frame (N, 3) metres, radius (N,) metres
SPHERE_FRAME, SPHERE_LOCAL, SPHERE_R = _spheres()
#: links that stand on the table (the base and link 1 turn on it) are not tested against it
SPHERE_VS_TABLE = SPHERE_FRAME >= 2


def sphere_centres(F: np.ndarray) -> np.ndarray:
    """Sphere centres (k, N, 3) base frame, metres, from joint frames F (k, 8, 4, 4)."""
    T = F[:, SPHERE_FRAME]                                                  # (k, N, 4, 4)
    return np.einsum("knij,nj->kni", T[..., :3, :3], SPHERE_LOCAL) + T[..., :3, 3]


def self_pairs(min_frames_apart: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Sphere index pairs (i, j) of links whose DH frames lie at least ``min_frames_apart``
    apart: the pairs the self-collision test covers (neighbouring links touch at their joint)."""
    i, j = np.triu_indices(len(SPHERE_FRAME), 1)
    keep = np.abs(SPHERE_FRAME[i] - SPHERE_FRAME[j]) >= min_frames_apart
    return i[keep], j[keep]


# --- the gripper (Menagerie ``xarm_gripper_base_link`` frame: z approach, y closing) ---------
#: each part's mesh bounding box in its own frame (lo (3,), hi (3,)) metres, left side (+y)
BASE_BOX = ((-0.0375, -0.0511, -0.0090), (0.0375, 0.0511, 0.1031))
OUTER_KNUCKLE_BOX = ((-0.0059, -0.0259, -0.0077), (0.0059, 0.0515, 0.0480))
INNER_KNUCKLE_BOX = ((-0.0141, -0.0060, -0.0060), (0.0141, 0.0414, 0.0480))
FINGER_BOX = ((-0.0160, -0.0260, -0.0059), (0.0160, 0.0059, 0.0610))
#: joint positions (Menagerie): outer knuckle pivot, inner knuckle pivot, the finger joint on the
#: outer knuckle (y, z); the pads' inner face lies 26.003 mm inside the finger joint (pad at
#: -24.003 mm, 2 mm half-thickness)
OUTER_PIVOT, INNER_PIVOT, FINGER_ON_KNUCKLE = (0.035, 0.059098), (0.020, 0.074098), (0.035465, 0.042039)
PAD_INSET_M = 0.026003
DRIVER_RANGE = (0.0, 0.85)                                # rad, Menagerie / xarm_ros drive joint
#: boxes per gripper: the base, then per side the finger, the outer and the inner knuckle
N_GRIPPER_BOXES = 7


def driver_angle(width: np.ndarray) -> np.ndarray:
    """The linkage angle (n,) rad that puts the pads' inner faces ``width`` (n,) metres apart,
    clipped to the drive joint's range (0 = open, 88.9 mm between the pads)."""
    L = np.hypot(*FINGER_ON_KNUCKLE)
    phi0 = np.arctan2(FINGER_ON_KNUCKLE[1], FINGER_ON_KNUCKLE[0])
    c = (np.asarray(width, float) / 2 + PAD_INSET_M - OUTER_PIVOT[0]) / L
    return np.clip(np.arccos(np.clip(c, -1.0, 1.0)) - phi0, *DRIVER_RANGE)


def gripper_boxes_grasp(width: np.ndarray, depth: np.ndarray) -> tuple:
    """The gripper's envelope boxes in each grasp frame: centres (n, 7, 3), sizes (n, 7, 3),
    Rs (n, 7, 3, 3) (columns the box axes), metres, for pad openings ``width`` (n,) and grasp
    depths ``depth`` (n,) (the flange at X = depth - ``PAD_CENTRE_M`` - ``TCP_OFFSET_M``)."""
    w, d = np.asarray(width, float).reshape(-1), np.asarray(depth, float).reshape(-1)
    n = len(w)
    th = driver_angle(w)
    ct, st = np.cos(th), np.sin(th)
    x0 = d - PAD_CENTRE_M - TCP_OFFSET_M                  # grasp X of the gripper frame's origin
    fy = OUTER_PIVOT[0] + FINGER_ON_KNUCKLE[0] * ct - FINGER_ON_KNUCKLE[1] * st
    fz = OUTER_PIVOT[1] + FINGER_ON_KNUCKLE[0] * st + FINGER_ON_KNUCKLE[1] * ct
    C, S = np.zeros((n, N_GRIPPER_BOXES, 3)), np.zeros((n, N_GRIPPER_BOXES, 3))
    R = np.tile(np.eye(3), (n, N_GRIPPER_BOXES, 1, 1))
    lo, hi = np.array(BASE_BOX)
    C[:, 0], S[:, 0] = _to_grasp((lo + hi) / 2, x0), _sizes(hi - lo, n)
    # the finger (no rotation: the four-bar keeps it parallel)
    flo, fhi = np.array(FINGER_BOX)
    z_lo, z_hi = fz + flo[2], fz + fhi[2]
    for side, k in ((1.0, 1), (-1.0, 4)):                 # left, right: mirrored in y
        yc = side * (fy + (flo[1] + fhi[1]) / 2)
        C[:, k] = np.stack([x0 + (z_lo + z_hi) / 2, yc, np.zeros(n)], 1)
        S[:, k] = np.stack([z_hi - z_lo, np.full(n, fhi[1] - flo[1]), np.full(n, fhi[0] - flo[0])], 1)
        for j, (box, piv) in enumerate(((OUTER_KNUCKLE_BOX, OUTER_PIVOT), (INNER_KNUCKLE_BOX, INNER_PIVOT))):
            blo, bhi = np.array(box)
            m = (blo + bhi) / 2                           # box centre in the knuckle frame (x, y, z)
            cy = piv[0] + m[1] * ct - m[2] * st           # rotated about the knuckle's x by th
            cz = piv[1] + m[1] * st + m[2] * ct
            C[:, k + 1 + j] = np.stack([x0 + cz, side * cy, np.zeros(n)], 1)
            S[:, k + 1 + j] = np.stack([np.full(n, bhi[2] - blo[2]), np.full(n, bhi[1] - blo[1]),
                                        np.full(n, bhi[0] - blo[0])], 1)
            # box axes in the grasp frame (X, Y, Z): its z (along the knuckle) and y turned by th
            ez = np.stack([ct, side * -st, np.zeros(n)], 1)
            ey = np.stack([st, side * ct, np.zeros(n)], 1)
            R[:, k + 1 + j] = np.stack([ez, ey, np.tile([0.0, 0.0, side], (n, 1))], axis=2)   # proper
    return C, S, R


def _to_grasp(p_gripper: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """A point (3,) of the gripper frame (x across, y closing, z approach) in grasp frames (n, 3)."""
    return np.stack([x0 + p_gripper[2], np.full(len(x0), p_gripper[1]), np.full(len(x0), p_gripper[0])], 1)


def _sizes(s_gripper: np.ndarray, n: int) -> np.ndarray:
    """Box sizes (3,) along the gripper frame's (x, y, z) as sizes (n, 3) along grasp (X, Y, Z)."""
    return np.tile([s_gripper[2], s_gripper[1], s_gripper[0]], (n, 1))
