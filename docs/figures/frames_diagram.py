"""Draw docs/img/frames.png: the table, cam, obj (box) and grasp frames of docs/frames.md.

Run from the repository root::

    .venv/bin/python docs/figures/frames_diagram.py

Everything drawn comes from the package: the camera pose from ``look_at_cam``, the box corners
from ``box_corners`` / ``CORNER_SIGNS``, gravity from ``Camera.gravity_cam``. The script also
checks that ``estimate_table_from_cam`` recovers the drawn table frame from points on the table,
so the figure shows the estimated-frame convention (origin where the optical axis meets the
table, x = camera x projected on the table). Metres throughout. Colours: x red, y green, z blue.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from goalgrasp_data.geometry.box3d import CORNER_SIGNS, EDGES, Box3D, box_corners  # noqa: E402
from goalgrasp_data.geometry.plane import estimate_table_from_cam  # noqa: E402
from goalgrasp_data.geometry.transforms import check_rigid, look_at_cam, transform_points  # noqa: E402
from goalgrasp_data.scene.model import Camera  # noqa: E402

OUT = ROOT / "docs" / "img" / "frames.png"
RGB = ("#d62728", "#2ca02c", "#1f77b4")          # x red, y green, z blue

# --- the scene (table frame, metres) -----------------------------------------------------------
K = np.array([[504.0, 0.0, 320.0], [0.0, 504.0, 288.0], [0.0, 0.0, 1.0]])   # 640x576 (Kinect NFOV-like)
IMAGE_WH = (640, 576)
EYE_TABLE = np.array([0.0, -0.50, 0.50])           # camera centre
TARGET_TABLE = np.zeros(3)                         # optical axis meets the table at the origin
BOX = Box3D.from_yaw(center=[0.17, 0.16, 0.05], size=[0.16, 0.07, 0.10], yaw=0.5)
GD = 0.03                                          # configured maximum grasp depth gd, metres
VIEWS = {"scene": (18.0, -58.0), "box": (34.0, -106.0), "grasp": (20.0, -105.0)}   # (elev, azim) degrees


def scene_camera() -> Camera:
    """The drawn camera: ``table_from_cam`` = ``look_at_cam`` (world = table frame, up = +z)."""
    table_from_cam = look_at_cam(EYE_TABLE, TARGET_TABLE, up=(0.0, 0.0, 1.0))
    return Camera(K, *IMAGE_WH, table_from_cam=table_from_cam)


def check_estimated_table(cam: Camera) -> None:
    """Raise if the plane fit of points on the drawn table does not give back the drawn frame."""
    g = np.linspace(-0.3, 0.3, 61)
    xy = np.stack(np.meshgrid(g, g + 0.1), -1).reshape(-1, 2)
    pts_table = np.column_stack([xy, np.zeros(len(xy))])
    pts_cam = transform_points(cam.cam_from_table, pts_table)
    est = estimate_table_from_cam(pts_cam, np.random.default_rng(0))
    if np.abs(est - cam.table_from_cam).max() > 1e-6:
        raise RuntimeError(f"estimated table_from_cam differs from the drawn one:\n{est}")


def extent_along(box: Box3D, u: np.ndarray) -> float:
    """Full extent (metres) of ``box`` along the unit direction ``u`` (same frame as the box)."""
    return float(np.sum(box.size * np.abs(box.R.T @ u)))


def top_grasp(box: Box3D, offset_x_obj: float = 0.0) -> np.ndarray:
    """A top-down grasp on ``box``: ``table_from_grasp`` (4, 4), columns [X, Y, Z | T].

    X approach = -z_obj (into the top face), Y closing = +y_obj (across the narrow side),
    Z = X x Y; T on the top face, ``offset_x_obj`` metres along x_obj from its centre.
    """
    X, Y = -box.R[:, 2], box.R[:, 1]
    T = box.center + box.R @ np.array([offset_x_obj, 0.0, 0.5 * box.size[2]])
    table_from_grasp = np.eye(4)
    table_from_grasp[:3, :3] = np.column_stack([X, Y, np.cross(X, Y)])
    table_from_grasp[:3, 3] = T
    return check_rigid(table_from_grasp, "table_from_grasp")


def frustum_table(cam: Camera, depth: float = 0.13) -> np.ndarray:
    """(4, 3) table-frame points: image corners (u, v) = (0,0), (W,0), (W,H), (0,H) at z-depth ``depth``."""
    W, H = IMAGE_WH
    uv1 = np.array([[0, 0, 1], [W, 0, 1], [W, H, 1], [0, H, 1]], dtype=np.float64)
    rays = uv1 @ np.linalg.inv(K).T                               # z = 1 in the cam frame
    return transform_points(cam.table_from_cam, depth * rays)


# --- drawing -----------------------------------------------------------------------------------
def draw_axes(ax, a_from_b: np.ndarray, length, names, lw: float = 2.2, fs: int = 10,
              label_gap=1.18) -> None:
    """Three arrows for the axes of frame b drawn in frame a, labelled ``names`` (x, y, z).

    length : metres, one for all axes or (3,) one per axis; label_gap likewise, in arrow lengths.
    """
    o = a_from_b[:3, 3]
    lengths = np.broadcast_to(np.asarray(length, dtype=np.float64), (3,))
    gaps = np.broadcast_to(np.asarray(label_gap, dtype=np.float64), (3,))
    for k in range(3):
        v = a_from_b[:3, k] * lengths[k]
        ax.quiver(*o, *v, color=RGB[k], lw=lw, arrow_length_ratio=0.18, zorder=4)
        ax.text(*(o + gaps[k] * v), names[k], color=RGB[k], fontsize=fs, ha="center", va="center",
                zorder=6)


def toward_viewer(elev: float, azim: float) -> np.ndarray:
    """(3,) unit vector from the scene towards a matplotlib viewer at ``elev``, ``azim`` degrees."""
    e, a = np.deg2rad(elev), np.deg2rad(azim)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def draw_box(ax, box: Box3D, numbers: bool, view: tuple[float, float], fs: int = 9) -> None:
    """Box edges (the three at the corner farthest from the viewer dashed) and a translucent fill;
    with ``numbers`` the corner indices in CORNER_SIGNS order. view : (elev, azim) degrees."""
    cor = box_corners(box.center[None], box.size[None], box.R[None])[0]        # (8, 3)
    far = int(np.argmin(cor @ toward_viewer(*view)))
    faces = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    ax.add_collection3d(Poly3DCollection([cor[f] for f in faces], facecolor="#f2c46d", alpha=0.18,
                                         edgecolor="none", zorder=1))
    for i, j in EDGES:
        hidden = far in (i, j)
        ax.plot(*cor[[i, j]].T, color="#8a5a00", lw=0.9 if hidden else 1.4, ls="--" if hidden else "-",
                zorder=2)
    if numbers:
        out = box.R @ (CORNER_SIGNS * 0.5 * box.size + CORNER_SIGNS * 0.016).T        # pushed outwards
        for k, p in enumerate(out.T + box.center):
            ax.scatter(*cor[k], color="#8a5a00", s=10, zorder=3)
            ax.text(*p, str(k), fontsize=fs, fontweight="bold", color="black", ha="center", va="center",
                    zorder=6)


def draw_table(ax, half: float = 0.28) -> None:
    """The table surface z = 0, a square of side 2 * ``half`` metres in front of the camera."""
    sq = np.array([[-half, -half + 0.1, 0], [half, -half + 0.1, 0], [half, half + 0.1, 0],
                   [-half, half + 0.1, 0]])
    ax.add_collection3d(Poly3DCollection([sq], facecolor="0.8", alpha=0.35, edgecolor="0.55"))


def draw_camera(ax, cam: Camera) -> None:
    """Camera centre, a small frustum, the optical axis (dashed, to the table origin) and cam axes."""
    c = cam.table_from_cam[:3, 3]
    fr = frustum_table(cam)
    for p in fr:
        ax.plot(*np.stack([c, p]).T, color="0.3", lw=0.9)
    ax.plot(*np.vstack([fr, fr[:1]]).T, color="0.3", lw=0.9)
    ax.text(*fr[0], " (u,v)=(0,0)", fontsize=7, color="0.25", ha="right", va="bottom")
    ax.plot(*np.stack([c, TARGET_TABLE]).T, color="0.45", lw=0.9, ls="--")
    draw_axes(ax, cam.table_from_cam, 0.09, ("$x_{cam}$", "$y_{cam}$", "$z_{cam}$"), label_gap=1.35)
    ax.text(*(c + [0.0, -0.02, 0.08]), "cam (OpenCV: x right,\ny down, z forward)", fontsize=8,
            ha="center", va="bottom")


def draw_dimension(ax, p0: np.ndarray, p1: np.ndarray, label: str, label_at: np.ndarray,
                   fs: int = 10, ha: str = "center") -> None:
    """A thin double-headed measuring line from p0 to p1 (table frame, metres) with a label."""
    for a, b in ((p0, p1), (p1, p0)):
        mid = 0.5 * (a + b)
        ax.quiver(*mid, *(b - mid), color="0.35", lw=0.9, arrow_length_ratio=0.25, zorder=4)
    ax.text(*label_at, label, fontsize=fs, fontstyle="italic", ha=ha, va="center", color="0.2", zorder=6)


def draw_gripper(ax, table_from_grasp: np.ndarray, w: float, d: float, fs: int = 9,
                 labels: bool = True) -> None:
    """Parallel-jaw outline: fingers at T +- (w/2) Y from the palm (T - 0.04 X) to T + d X.

    With ``labels``: the points T and T + d X and measuring lines for w and d.
    """
    X, Y, T = table_from_grasp[:3, 0], table_from_grasp[:3, 1], table_from_grasp[:3, 3]
    palm, tip = T - 0.04 * X, T + d * X
    for s in (-1.0, 1.0):
        ax.plot(*np.stack([palm + s * 0.5 * w * Y, tip + s * 0.5 * w * Y]).T, color="0.15", lw=3.0, zorder=3)
    ax.plot(*np.stack([palm - 0.5 * w * Y, palm + 0.5 * w * Y]).T, color="0.15", lw=3.0, zorder=3)
    ax.plot(*np.stack([palm, palm - 0.035 * X]).T, color="0.15", lw=3.0, zorder=3)
    ax.scatter(*T, color="black", s=26, depthshade=False, zorder=5)
    ax.scatter(*tip, color="#9467bd", s=26, depthshade=False, zorder=5)
    if not labels:
        return
    ax.text(*(T - 0.008 * X), "T", fontsize=fs + 2, fontweight="bold", ha="center", va="bottom", zorder=6)
    lead = tip + (0.5 * w + 0.012) * Y                            # label left of the +Y finger, with a leader
    ax.plot(*np.stack([tip, lead]).T, color="#9467bd", lw=0.8, ls=":", zorder=4)
    ax.text(*lead, "T + d X ", fontsize=fs, color="#9467bd", ha="right", va="center", zorder=6)
    side = -(0.5 * w + 0.02) * Y                                  # measuring line for d, beside the -Y finger
    draw_dimension(ax, T + side, tip + side, "d", T + 0.5 * d * X + side * 1.35, fs + 1)
    lift = palm - 0.018 * X                                       # measuring line for w, above the palm
    draw_dimension(ax, lift - 0.5 * w * Y, lift + 0.5 * w * Y, "w", lift - 0.012 * X + 0.018 * Y, fs + 1)


def draw_floor(ax, center: np.ndarray, half: float) -> None:
    """A patch of table (z = 0) around ``center`` for context when the axes are hidden."""
    x, y = center[0], center[1]
    sq = [[x - half, y - half, 0], [x + half, y - half, 0], [x + half, y + half, 0], [x - half, y + half, 0]]
    ax.add_collection3d(Poly3DCollection([sq], facecolor="0.85", alpha=0.4, edgecolor="0.7", zorder=0))


def set_view(ax, lo, hi, elev: float, azim: float, axes: bool = True) -> None:
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_aspect("equal")
    ax.view_init(elev=elev, azim=azim)
    ax.set_proj_type("ortho")
    ax.computed_zorder = False                                    # draw by zorder: floor, box, lines, labels
    if not axes:
        ax.set_axis_off()
        return
    ax.set_xlabel("x_table (m)", fontsize=8, labelpad=-6)
    ax.set_ylabel("y_table (m)", fontsize=8, labelpad=-6)
    ax.set_zlabel("z_table (m)", fontsize=8, labelpad=-6)
    ax.tick_params(labelsize=6, pad=-2)


def panel_scene(ax, cam: Camera) -> None:
    draw_table(ax)
    draw_axes(ax, np.eye(4), 0.12, ("$x_{table}$", "$y_{table}$", "$z_{table}$"))
    g0 = np.array([-0.2, 0.25, 0.3])
    ax.quiver(*g0, 0, 0, -0.14, color="black", lw=2.0, arrow_length_ratio=0.2)
    ax.text(*(g0 + [0.01, 0, -0.07]), "  gravity\n  $-z_{table}$", fontsize=8, ha="left")
    draw_camera(ax, cam)
    draw_box(ax, BOX, numbers=False, view=VIEWS["scene"])
    ax.text(*(BOX.center + [0.0, 0.0, 0.08]), "box: (b), (c)", fontsize=8, ha="center")
    gc = cam.gravity_cam
    ax.set_title("(a) table frame, cam frame, gravity\n"
                 f"$g_{{cam}}$ = cam_from_table[:3,:3] @ [0,0,-1] = [{gc[0]:.2f}, {gc[1]:.2f}, {gc[2]:.2f}]",
                 fontsize=9)
    ax.text2D(0.02, 0.02, "table origin: where the optical axis (dashed) meets the table;\n"
              "$x_{table}$ = $x_{cam}$ projected on the table (the estimated frame)",
              transform=ax.transAxes, fontsize=7.5)
    set_view(ax, (-0.28, -0.5, 0.0), (0.28, 0.38, 0.56), *VIEWS["scene"])


def panel_box(ax) -> None:
    draw_floor(ax, BOX.center, 0.12)
    draw_box(ax, BOX, numbers=True, view=VIEWS["box"], fs=13)
    draw_axes(ax, BOX.frame_from_obj, 0.5 * BOX.size + 0.03, ("$x_{obj}$", "$y_{obj}$", "$z_{obj}$"),
              lw=2.2, fs=12, label_gap=1.14)
    ax.set_title("(b) obj (box) frame and corner order\n"
                 f"yaw-only box on the table: size = [{BOX.size[0]:.2f}, {BOX.size[1]:.2f}, "
                 f"{BOX.size[2]:.2f}] m, yaw = {BOX.yaw:.2f} rad", fontsize=9)
    ax.text2D(0.02, 0.02, "origin at the box centre, axes = columns of R;\n"
              "0-3 bottom face (-z), counter-clockwise seen from +z,\nstarting at (-x, -y); "
              "corner k+4 above corner k", transform=ax.transAxes, fontsize=8)
    c = BOX.center
    set_view(ax, c - [0.1, 0.1, 0.09], c + [0.1, 0.1, 0.09], *VIEWS["box"], axes=False)


def panel_grasp(ax, table_from_grasp: np.ndarray, w: float, d: float) -> None:
    draw_floor(ax, BOX.center, 0.12)
    draw_box(ax, BOX, numbers=False, view=VIEWS["grasp"])
    draw_gripper(ax, table_from_grasp, w, d, fs=10)
    draw_axes(ax, table_from_grasp, 0.05, ("X approach", "Y closing", "Z = X × Y"), lw=2.8, fs=10,
              label_gap=(1.3, 1.3, 2.0))
    ax.set_title("(c) grasp frame R = [X, Y, Z] at T on the surface\n"
                 f"fingertips at T + d X; width w = {w:.2f} m, depth d = {d:.2f} m", fontsize=9)
    ax.text2D(0.02, 0.02, "X approach (into the object), Y closing (finger motion), Z = X × Y;\n"
              "here a top grasp: X = $-z_{obj}$, Y = $y_{obj}$, so Z = $x_{obj}$",
              transform=ax.transAxes, fontsize=8)
    T = table_from_grasp[:3, 3]
    set_view(ax, T - [0.09, 0.09, 0.11], T + [0.09, 0.09, 0.08], *VIEWS["grasp"], axes=False)


def main() -> Path:
    cam = scene_camera()
    check_estimated_table(cam)
    table_from_grasp = top_grasp(BOX)
    X, Y = table_from_grasp[:3, 0], table_from_grasp[:3, 1]
    w, d = extent_along(BOX, Y), min(0.5 * extent_along(BOX, X), GD)     # width w, depth d = min(l/2, gd)
    cam_from_obj = cam.cam_from_table @ BOX.frame_from_obj        # names chain: cam <- table <- obj
    corners_cam = transform_points(cam_from_obj, CORNER_SIGNS * 0.5 * BOX.size)
    if not (np.allclose(corners_cam, BOX.transformed(cam.cam_from_table).corners()) and
            np.all(corners_cam[:, 2] > 0)):
        raise RuntimeError("box corners in the cam frame disagree, or the box is behind the camera")
    fig = plt.figure(figsize=(17.0, 6.2), dpi=120)
    panel_scene(fig.add_subplot(1, 3, 1, projection="3d"), cam)
    panel_box(fig.add_subplot(1, 3, 2, projection="3d"))
    panel_grasp(fig.add_subplot(1, 3, 3, projection="3d"), table_from_grasp, w, d)
    fig.text(0.5, 0.015, "colours: x red, y green, z blue.  All frames right-handed, metres.  "
             "Transforms a_from_b: p_a = a_from_b @ p_b.", ha="center", fontsize=8.5)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.04, top=0.92, wspace=0.0)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, metadata={"Software": None})
    plt.close(fig)
    return OUT


if __name__ == "__main__":
    print(main())
