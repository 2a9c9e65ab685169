"""The collision world ``check-xarm`` checks a scene's grasps in, built from the dataset scene
alone (so ``replay-xarm`` builds the same one again): which detections are targets, the boxes
grown by their measured uncertainty, the capture's observed points, and the room (the camera,
its stand, the user's keep-out boxes).

Frames: the robot ``base`` frame (z up), metres, unless a name says otherwise (``_table``,
``_cam``: the OpenCV camera frame). Boxes are ``(centres (b, 3), sizes (b, 3), Rs (b, 3, 3))``,
full edge lengths, columns of R the box axes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from goalgrasp_data.errors import ConfigError

#: Azure Kinect DK body, 103 x 39 x 126 mm (width x height x depth; Microsoft, "Azure Kinect DK
#: hardware specifications", physical dimensions), the paper's camera. Camera frame x, y, z.
CAMERA_BODY_M = (0.103, 0.039, 0.126)
#: a light stand / tripod column: 40 mm square (our stated default; stands sold for depth
#: cameras have 25-35 mm tubes, plus clamps)
POLE_M = 0.04
#: the share of a detection's points inside a more confident detection's box that makes it
#: "explained" (the task's "most of its points")
EXPLAINED_SHARE = 0.5
#: a point within this of a more confident box counts as inside it (a surface seen from above
#: scatters about its box face by the depth noise; our choice)
EXPLAIN_TOL_M = 0.01
#: the confidence below which a detection is no target unless named. Measured with the shipped
#: RCV model on 90 held-out synthetic scenes (seeds 995 and 996; docs/examples/xarm_box_margins.py,
#: docs/xarm.md): of 249 detections 10 are phantoms (not an object's most confident detection),
#: the most confident of those the explained rule misses scores 0.083; 0.1 leaves none as a
#: target and drops 13 of the 239 true detections (0.2: 29, 0.3: 52)
DEFAULT_MIN_CONF = 0.1


@dataclass(frozen=True)
class WorldConfig:
    """How the collision world is built (all recorded in the report and its digest)."""

    min_conf: float = DEFAULT_MIN_CONF         # detections below it are no targets unless named
    explained_share: float = EXPLAINED_SHARE   # share of points inside a more confident box
    targets: tuple[str, ...] = ()              # named targets: "INDEX", "SCENE/INDEX" or a category
    margins: str = "measured"                  # "measured" (box_margins.MARGINS_M) or "none"
    points: bool = True                        # observed points as obstacles
    points_above_m: float = 0.01               # only points this far above the table plane
    points_voxel_m: float = 0.005              # thinned to one point per cube of this edge
    max_points: int = 20000                    # coarser cubes until at most this many
    camera: bool = True                        # the camera body as a keep-out box
    camera_body_m: tuple[float, float, float] = CAMERA_BODY_M   # camera frame x, y, z edges
    stand: str = "pole"                        # "pole" (down to the table plane) or "none"
    pole_m: float = POLE_M                     # the pole's square section edge
    keepout: tuple = field(default=())         # user boxes, base frame: ((name, c, s, R), ...)

    def __post_init__(self):
        problems = []
        if not 0.0 <= self.min_conf <= 1.0:
            problems.append(f"min_conf must lie in [0, 1], got {self.min_conf}")
        if not 0.0 < self.explained_share <= 1.0:
            problems.append(f"explained_share must lie in (0, 1], got {self.explained_share}")
        if self.margins not in ("measured", "none"):
            problems.append(f"margins must be 'measured' or 'none', got {self.margins!r}")
        if self.stand not in ("pole", "none"):
            problems.append(f"stand must be 'pole' or 'none', got {self.stand!r}")
        for name in ("points_above_m", "points_voxel_m", "pole_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                problems.append(f"{name} must be a positive number of metres, got {v}")
        if not (len(self.camera_body_m) == 3 and all(np.isfinite(x) and x > 0 for x in self.camera_body_m)):
            problems.append(f"camera_body_m must be three positive edges in metres, got {self.camera_body_m}")
        if self.max_points < 1:
            problems.append(f"max_points must be >= 1, got {self.max_points}")
        if problems:
            raise ConfigError("check-xarm world: " + "; ".join(problems))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["targets"] = list(self.targets)
        d["camera_body_m"] = list(self.camera_body_m)
        d["keepout"] = [{"name": n, "center": list(c), "size": list(s), "R": [list(r) for r in R]}
                        for n, c, s, R in self.keepout]
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = "report world") -> "WorldConfig":
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: must be an object, got {type(d).__name__}")
        known = set(cls.__dataclass_fields__)
        extra = sorted(set(d) - known)
        if extra:
            raise ConfigError(f"{where}: unknown field(s) {extra}; known: {sorted(known)}")
        kw = dict(d)
        if "targets" in kw:
            kw["targets"] = tuple(str(x) for x in kw["targets"])
        if "camera_body_m" in kw:
            kw["camera_body_m"] = tuple(float(x) for x in kw["camera_body_m"])
        if "keepout" in kw:
            kw["keepout"] = parse_keepout({"boxes": kw["keepout"]}, where)
        return cls(**kw)


def parse_keepout(data, where: str) -> tuple:
    """Keep-out boxes from a JSON value ``{"boxes": [{"name", "center" (3), "size" (3), "R"
    (3x3, optional, default identity)}, ...]}`` (or the bare list), base frame, metres. Returns
    ``((name, center, size, R), ...)`` of tuples. Raises ConfigError naming ``where``, the box
    and the field: centres and rotations finite, sizes finite and positive, R a rotation."""
    boxes = data.get("boxes") if isinstance(data, dict) else data
    if not isinstance(boxes, list):
        raise ConfigError(f"{where}: keep-out boxes must be a list under \"boxes\" "
                          '(e.g. {"boxes": [{"name": "shelf", "center": [0.3, 0.4, 0.2], "size": [0.5, 0.1, 0.4]}]})')
    out, problems = [], []
    for i, b in enumerate(boxes):
        at = f"boxes[{i}]"
        if not isinstance(b, dict):
            problems.append(f"{at}: must be an object with center and size")
            continue
        unknown = sorted(set(b) - {"name", "center", "size", "R"})
        if unknown:
            problems.append(f"{at}: unknown field(s) {unknown} (known: name, center, size, R)")
        vals = {}
        for key, shape in (("center", (3,)), ("size", (3,)), ("R", (3, 3))):
            v = b.get(key, np.eye(3).tolist() if key == "R" else None)
            try:
                arr = np.asarray(v, float)
            except (TypeError, ValueError):
                arr = np.zeros(0)
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                problems.append(f"{at}.{key}: must be {'x'.join(map(str, shape))} finite numbers (metres, base frame), "
                                f"got {v!r}")
                continue
            vals[key] = arr
        if "size" in vals and not np.all(vals["size"] > 0):
            problems.append(f"{at}.size: every edge must be positive (metres), got {vals['size'].tolist()}")
        if "R" in vals:
            R = vals["R"]
            if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6:
                problems.append(f"{at}.R: must be a rotation matrix (columns the box axes)")
        name = b.get("name", f"keepout_{i}")
        if not isinstance(name, str):
            problems.append(f"{at}.name: must be a string, got {name!r}")
        if len(vals) == 3 and not problems:
            out.append((name, tuple(vals["center"].tolist()), tuple(vals["size"].tolist()),
                        tuple(tuple(r) for r in vals["R"].tolist())))
    if problems:
        raise ConfigError(f"{where}: " + "; ".join(problems))
    return tuple(out)


def read_keepout(path) -> tuple:
    """Keep-out boxes from a JSON file (``parse_keepout``)."""
    from goalgrasp_data.config_io import load_json_file

    return parse_keepout(load_json_file(path), str(path))


def object_margins(categories: list[str], cfg: WorldConfig) -> np.ndarray:
    """(k,) metres each detected box grows by on every side: its class's measured uncertainty
    (``box_margins.MARGINS_M``, the classes it lacks the largest figure), 0 with ``margins='none'``."""
    from goalgrasp_data.xarm.box_margins import MARGINS_M

    if cfg.margins == "none":
        return np.zeros(len(categories))
    worst = max(MARGINS_M.values())
    return np.array([MARGINS_M.get(c, worst) for c in categories], float)


def grow_boxes(centers, sizes, Rs, margin_m) -> tuple:
    """Boxes (table frame, metres) grown by ``margin_m`` (k,) on every side but below the table:
    a box axis along the table normal (``|R[2, axis]| > 0.99``, RCV's yaw boxes) grows up by the
    margin and down only to the table plane (z = 0; the plane is measured, not detected); other
    axes by the margin both ways. Returns new (centres, sizes, Rs)."""
    c, s, R = (np.array(x, float) for x in (centers, sizes, Rs))
    m = np.asarray(margin_m, float).reshape(-1)
    s = s + 2 * m[:, None]
    up = np.abs(R[:, 2, :]).argmax(axis=1)                                 # the box axis nearest table z
    k = np.arange(len(c))
    vertical = np.abs(R[k, 2, up]) > 0.99
    half = 0.5 * (s[k, up] - 2 * m)                                        # the ungrown half height
    bottom = c[:, 2] - half
    new_bottom = np.where(bottom - m < 0, np.minimum(bottom, 0.0), bottom - m)
    top = c[:, 2] + half + m
    v = np.flatnonzero(vertical)
    s[v, up[v]] = (top - new_bottom)[v]
    c[v, 2] = 0.5 * (top + new_bottom)[v]
    return c, s, R


def observed_points_table(a: dict, cfg: WorldConfig) -> np.ndarray:
    """The capture's points (p, 3) more than ``points_above_m`` above the table, table frame,
    metres, from the scene's ``depth``, ``camera/K`` and ``camera/table_from_cam``; thinned to one
    per ``points_voxel_m`` cube, the cube doubled until at most ``max_points`` remain. (0, 3)
    where the scene stores no depth."""
    from goalgrasp_data.grasp.observed import observation_from_depth, thin_points

    if "depth" not in a:
        return np.zeros((0, 3))
    T = np.asarray(a["camera/table_from_cam"], float)
    P = observation_from_depth(a["depth"], a["camera/K"], T, cfg.points_above_m, cfg.points_voxel_m).points_cam
    v = cfg.points_voxel_m
    while len(P) > cfg.max_points:                     # a few passes at most: each halves the density
        v *= 2
        P = thin_points(P, v)
    return P @ T[:3, :3].T + T[:3, 3]


def target_status(conf: np.ndarray, boxes_table: tuple, points_table: np.ndarray, categories: list[str],
                  scene_id: str, cfg: WorldConfig) -> tuple[np.ndarray, list[str | None], np.ndarray]:
    """Which detections are targets (k,) bool, why each other one is not (None for targets), and
    ``explained_by`` (k,) int the more confident detection that explains one (-1: none).
    Boxes (table frame) ungrown; ``points_table`` (p, 3) the observed points. A detection named
    in ``cfg.targets`` (its index, ``scene_id/index`` or its category) is a target; else one
    below ``min_conf`` is not, nor one at least ``explained_share`` of whose points lie inside a
    more confident detection's box."""
    from goalgrasp_data.geometry.box3d import points_in_boxes

    k = len(conf)
    named = np.array([str(j) in cfg.targets or f"{scene_id}/{j}" in cfg.targets or categories[j] in cfg.targets
                      for j in range(k)], bool)
    why: list[str | None] = [None] * k
    explained_by = np.full(k, -1)
    if len(points_table) and k:
        own = points_in_boxes(points_table, *boxes_table)
        inside = points_in_boxes(points_table, *boxes_table, margin=EXPLAIN_TOL_M)
    else:
        own = inside = np.zeros((0, k), bool)
    n_in = own.sum(axis=0)
    more = conf[None, :] > conf[:, None]                                   # (j, i): i more confident than j
    # share of j's points inside the box of any more confident detection
    expl = (own[:, :, None] & inside[:, None, :] & more[None]).any(axis=2).sum(axis=0) if k else np.zeros(0)
    for j in range(k):                                                     # per object, not per point
        if named[j]:
            continue
        if conf[j] < cfg.min_conf:
            why[j] = f"confidence {conf[j]:.3f} below --min-conf {cfg.min_conf}"
        elif n_in[j] and expl[j] / n_in[j] >= cfg.explained_share:
            by = np.flatnonzero((own[:, j, None] & inside & more[j][None]).any(axis=0))
            by = int(by[np.argmax(conf[by])])
            explained_by[j] = by
            why[j] = (f"{expl[j] / n_in[j]:.0%} of its {int(n_in[j])} observed points lie inside object {by}'s box "
                      f"({categories[by]}, confidence {conf[by]:.3f}): explained by another detection")
    return np.array([w is None for w in why], bool), why, explained_by


def room_boxes(base_from_cam: np.ndarray, base_from_table: np.ndarray, cfg: WorldConfig) -> list[tuple]:
    """The room's boxes, base frame: the camera body (``camera``; its front face on the optical
    centre, axes the camera's), the stand (``stand='pole'``: a vertical ``pole_m`` square column along the
    table normal from the body's lowest corner down to the table plane, under the body's
    centre) and the user's keep-out boxes. Returns [(name, center (3), size (3), R (3, 3))]."""
    from goalgrasp_data.geometry.box3d import box_corners

    Bc = np.asarray(base_from_cam, float)
    s = np.asarray(cfg.camera_body_m, float)
    c = Bc[:3, :3] @ np.array([0.0, 0.0, -s[2] / 2]) + Bc[:3, 3]
    out = [("camera", c, s, Bc[:3, :3])] if cfg.camera else []
    if cfg.camera and cfg.stand == "pole":
        Tb = np.asarray(base_from_table, float)
        table_from_base = np.linalg.inv(Tb)
        c_t = table_from_base[:3, :3] @ c + table_from_base[:3, 3]
        low = (box_corners(c[None], s[None], Bc[None, :3, :3])[0] @ table_from_base[:3, :3].T
               + table_from_base[:3, 3])[:, 2].min()
        if low > 0:
            ctr_t = np.array([c_t[0], c_t[1], low / 2])
            out.append(("camera_stand", Tb[:3, :3] @ ctr_t + Tb[:3, 3], np.array([cfg.pole_m, cfg.pole_m, low]),
                        Tb[:3, :3].copy()))
    out += [(n, np.asarray(c_, float), np.asarray(s_, float), np.asarray(R_, float)) for n, c_, s_, R_ in cfg.keepout]
    return out
