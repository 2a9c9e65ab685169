"""What real rooms have, for synthetic scenes: a finite table above a floor with walls and
furniture beyond it, a tote seen straight down, a shelf bin seen horizontally, textured tables,
and the depth artefacts of real sensors (``SynthConfig.room``, docs/synth.md "Rooms").

Frames and units: everything is in the table frame of the scene (metres, z up), whose z = 0
plane is the support the objects stand on: the table top (``room``, ``textured``, ``table``), the
tote's floor (``tote``) or the shelf bin's floor (``shelf``). Images are in the OpenCV camera frame.

Determinism: the scene kind, the room's layout, its colours and the depth artefacts are drawn
from ``room_rng(seed, index)``, a stream of its own beside the scene's ``scene_rng``; the camera
of a room kind and its objects are drawn from the scene's rng as a table scene draws them. With
no ``room`` (``SynthConfig.room is None``) nothing here runs and scenes are what they always were.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import trimesh

from goalgrasp_data.errors import ConfigError
from goalgrasp_data.geometry.box3d import Box3D, box_corners
from goalgrasp_data.geometry.transforms import invert_rigid, look_at_cam
from goalgrasp_data.synth import exact

#: scene kinds: ``table`` (the tabletop scenes of ``SynthConfig``, a table wider than the view),
#: ``room`` (a finite table 0.6-0.8 m above a floor, its edge, legs or slab in view, one or two
#: walls behind, furniture and objects beyond it), ``tote`` (objects in a box with a floor and
#: walls, the camera straight down), ``shelf`` (objects in a shelf bin with floor, back, sides and
#: the board above, the camera nearly horizontal) and ``textured`` (a table scene whose table has
#: a strong colour texture: checks, tiles, stripes, marble or speckle)
KINDS = ("table", "room", "tote", "shelf", "textured")
SUPPORT = {"table": "table top", "room": "table top", "textured": "table top", "tote": "tote floor",
           "shelf": "shelf bin floor"}
TEXTURES = ("checker", "tiles", "stripes", "marble", "speckle")
_ROOM_STREAM = 0x524F4F4D          # "ROOM": the room's own rng stream beside scene_rng(seed, index)


@dataclass(frozen=True)
class DepthNoise:
    """Depth as real sensors give it, applied after ``render.NoiseModel`` (lengths in metres, image
    sizes in pixels; a probability of 0 or a size of 0 turns that artefact off).

    - ``edge_holes_px`` / ``edge_hole_prob``: holes beside depth discontinuities over ``jump_m``,
      a band this many pixels wide on the far side of the edge;
    - ``flying_prob``: the pixels right at an edge take a depth between the two sides (mixed or
      flying pixels), uniformly 15-85 % of the way from the near to the far side;
    - ``shadow_baseline_m``: a projector (structured light, active stereo) this far along the
      camera's +x axis; surface points it cannot see have no reading (shadow holes);
    - ``crop_px`` (low, high): each image border loses a band of a width drawn in this range;
      ``crop_value`` ``zero`` or ``nan`` is what the band holds in memory (a capture's depth.png
      stores both as 0, no reading);
    - ``sparse_keep``: the fraction of pixels that keep a reading (1 = dense); ``sparse_pattern``
      ``random`` (independent pixels) or ``lines`` (every k-th row, as a scanning sensor).
    """

    edge_holes_px: int = 2
    edge_hole_prob: float = 0.7
    flying_prob: float = 0.5
    jump_m: float = 0.02
    shadow_baseline_m: float = 0.05
    crop_px: tuple[int, int] = (0, 12)
    crop_value: str = "zero"
    sparse_keep: float = 1.0
    sparse_pattern: str = "random"

    def __post_init__(self):
        _check(self.edge_holes_px >= 0 and self.edge_holes_px <= 16, "depth_noise.edge_holes_px", self.edge_holes_px,
               "an integer 0..16")
        for k in ("edge_hole_prob", "flying_prob"):
            _check(0.0 <= getattr(self, k) <= 1.0, f"depth_noise.{k}", getattr(self, k), "in [0, 1]")
        _check(0.0 < self.sparse_keep <= 1.0, "depth_noise.sparse_keep", self.sparse_keep, "in (0, 1]")
        _check(0.001 <= self.jump_m <= 1.0, "depth_noise.jump_m", self.jump_m, "in [0.001, 1] m")
        _check(0.0 <= self.shadow_baseline_m <= 0.5, "depth_noise.shadow_baseline_m", self.shadow_baseline_m,
               "in [0, 0.5] m")
        lo, hi = self.crop_px
        _check(0 <= lo <= hi <= 256, "depth_noise.crop_px", list(self.crop_px), "[low, high] with 0 <= low <= high <= 256")
        _check(self.crop_value in ("zero", "nan"), "depth_noise.crop_value", self.crop_value, "zero or nan")
        _check(self.sparse_pattern in ("random", "lines"), "depth_noise.sparse_pattern", self.sparse_pattern,
               "random or lines")


@dataclass(frozen=True)
class RoomConfig:
    """``SynthConfig.room``: the scene kinds and their weights (``KINDS``), drawn per scene, and
    the depth-sensor model (``DepthNoise`` or None for the plain ``NoiseModel`` only). Lengths in
    metres: ``floor_drop_m`` the table top's height above the floor (room), ``room_table_m`` the
    ranges of the room table's (width, depth)."""

    kinds: tuple[tuple[str, float], ...] = (("room", 1.0),)
    depth_noise: DepthNoise | None = None
    floor_drop_m: tuple[float, float] = (0.6, 0.8)
    room_table_m: tuple[tuple[float, float], tuple[float, float]] = ((0.8, 1.4), (0.6, 0.9))

    def __post_init__(self):
        names = [k for k, _ in self.kinds]
        if not names or set(names) - set(KINDS):
            raise ConfigError(f"room.kinds: names must be among {', '.join(KINDS)}, got {names}")
        if any(w < 0 for _, w in self.kinds) or sum(w for _, w in self.kinds) <= 0:
            raise ConfigError(f"room.kinds: weights must be >= 0 and not all 0, got {dict(self.kinds)}")
        lo, hi = self.floor_drop_m
        _check(0.2 <= lo <= hi <= 2.0, "room.floor_drop_m", list(self.floor_drop_m), "[low, high] within 0.2..2 m")

    def record(self) -> dict:
        """The settings as plain data (a manifest's ``room``, the pipeline's ``source.room``)."""
        d = {"kinds": dict(self.kinds), "floor_drop_m": list(self.floor_drop_m)}
        if self.depth_noise is not None:
            dn = asdict(self.depth_noise)
            dn["crop_px"] = list(dn["crop_px"])
            d["depth_noise"] = dn
        return d


def _check(ok, name, value, what):
    if not ok:
        raise ConfigError(f"{name}: {value!r} must be {what}")


def room_config_of(d) -> RoomConfig | None:
    """A ``RoomConfig`` from its plain form (a pipeline's ``source.room``, ``synth.json``'s
    ``room``): ``{kinds: {room: 1, tote: 1, ...}, depth_noise: {...} | true | null, floor_drop_m:
    [lo, hi]}``; None stays None. Unknown keys and bad values raise ``ConfigError`` naming them."""
    if d is None:
        return None
    if not isinstance(d, dict):
        raise ConfigError(f"room: must be a mapping like {{kinds: {{room: 1, tote: 1}}}}, got {d!r}")
    extra = set(d) - {"kinds", "depth_noise", "floor_drop_m"}
    if extra:
        raise ConfigError(f"room: unknown keys {sorted(extra)}; use kinds, depth_noise, floor_drop_m")
    kw = {}
    kinds = d.get("kinds", {"room": 1.0})
    if not isinstance(kinds, dict):
        raise ConfigError(f"room.kinds: must map kind to weight, e.g. {{room: 1, tote: 1}}, got {kinds!r}")
    bad = sorted(set(kinds) - set(KINDS))
    if bad:
        raise ConfigError(f"room.kinds: unknown kinds {bad}; use {', '.join(KINDS)}")
    try:
        kw["kinds"] = tuple((k, float(kinds[k])) for k in KINDS if k in kinds)   # generator order, not the file's
    except (TypeError, ValueError):
        raise ConfigError(f"room.kinds: weights must be numbers, got {kinds}") from None
    if "floor_drop_m" in d:
        fd = d["floor_drop_m"]
        if not (isinstance(fd, (list, tuple)) and len(fd) == 2):
            raise ConfigError(f"room.floor_drop_m: must be [low, high] metres, got {fd!r}")
        kw["floor_drop_m"] = (float(fd[0]), float(fd[1]))
    dn = d.get("depth_noise")
    if dn is True:
        kw["depth_noise"] = DepthNoise()
    elif isinstance(dn, dict):
        fields = set(DepthNoise.__dataclass_fields__)
        unknown = sorted(set(dn) - fields)
        if unknown:
            raise ConfigError(f"room.depth_noise: unknown keys {unknown}; use {', '.join(sorted(fields))}")
        dd = dict(dn)
        if "crop_px" in dd:
            cp = dd["crop_px"]
            if not (isinstance(cp, (list, tuple)) and len(cp) == 2):
                raise ConfigError(f"room.depth_noise.crop_px: must be [low, high] pixels, got {cp!r}")
            dd["crop_px"] = (int(cp[0]), int(cp[1]))
        if "edge_holes_px" in dd:
            dd["edge_holes_px"] = int(dd["edge_holes_px"])
        try:
            kw["depth_noise"] = DepthNoise(**dd)
        except TypeError as e:
            raise ConfigError(f"room.depth_noise: {e}") from None
    elif dn not in (None, False):
        raise ConfigError(f"room.depth_noise: must be a mapping, true or null, got {dn!r}")
    return RoomConfig(**kw)


def room_rng(seed: int, index: int) -> np.random.Generator:
    """The room's own random stream of scene ``index`` (kind, layout, colours, depth artefacts)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), _ROOM_STREAM]))


def draw_kind(room: RoomConfig, rrng: np.random.Generator) -> str:
    names = [k for k, _ in room.kinds]
    w = np.array([x for _, x in room.kinds], dtype=float)
    return names[int(rrng.choice(len(names), p=w / w.sum()))]


# ----------------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class Rect:
    """A rectangle in the table's xy plane (metres): ``center`` (2,), half sides ``half`` (2,),
    turned by ``yaw`` radians about +z. The support region objects must stand inside."""

    center: np.ndarray
    half: np.ndarray
    yaw: float

    def holds(self, box: Box3D, margin: float) -> bool:
        """Whether ``box``'s footprint lies inside with ``margin`` metres to spare."""
        c = box_corners(box.center[None], box.size[None], box.R[None])[0][:, :2] - self.center
        local = exact.mm(c, exact.rot_z(self.yaw)[:2, :2])
        return bool(np.all(np.abs(local) <= self.half - margin))


def slab(center, extents, yaw: float = 0.0) -> trimesh.Trimesh:
    """A box mesh (table frame) of ``extents`` (3,) centred at ``center`` (3,), turned by ``yaw``."""
    m = trimesh.creation.box(extents=np.asarray(extents, dtype=float))
    T = np.eye(4)
    T[:3, :3] = exact.rot_z(yaw)
    T[:3, 3] = center
    return trimesh.Trimesh(exact.snap(exact.transform(T, m.vertices)), m.faces, process=False)   # synth.exact


@dataclass
class Part:
    """A piece of the room (not an object: mask 0, no box): its mesh (table frame), albedo
    ``rgb`` (3,) in [0, 1] and the texture that modulates it (``TEXTURES`` or "plain")."""

    name: str
    mesh: trimesh.Trimesh
    rgb: np.ndarray
    texture: str = "plain"
    texture_scale_m: float = 0.05


@dataclass
class Layout:
    """A scene kind's surroundings: ``parts`` (rendered, mask 0), the ``support`` rectangle the
    objects must stand inside (None: the whole table), the ``planes`` of the room other than the
    support (name, unit normal (3,), a point (3,), table frame) and what ``gt.json`` records."""

    kind: str
    parts: list[Part] = field(default_factory=list)
    support: Rect | None = None
    planes: list[tuple[str, np.ndarray, np.ndarray]] = field(default_factory=list)
    record: dict = field(default_factory=dict)
    table_texture: str | None = None        # textured: the table's pattern
    table_texture_scale_m: float = 0.05
    table_rgb2: np.ndarray | None = None    # textured: the pattern's second colour
    max_objects: int | None = None
    max_height: float | None = None         # shelf: objects stand lower than the board above


def _towards_camera(table_from_cam) -> np.ndarray:
    u = np.asarray(table_from_cam, dtype=float)[:2, 3].copy()
    n = exact.norm(u)
    return exact.snap(u / n) if n > 1e-9 else np.array([0.0, -1.0])


def _rgb(rrng, base, jitter=0.06):
    return np.clip(np.asarray(base, dtype=float) * rrng.uniform(0.85, 1.15) + rrng.uniform(-jitter, jitter, 3), 0, 1)


def room_layout(table_from_cam, rrng, room: RoomConfig) -> Layout:
    """A ``room``: a table (top at z = 0, ``room_table_m``, slab 3-5 cm) whose near edge lies
    12-25 cm beyond the look-at point towards the camera, on four legs or a slab down to the
    floor (``floor_drop_m`` below), a back wall 0.15-0.8 m behind the table's far edge and on
    half the scenes a side wall, 1-3 pieces of furniture (boxes on the floor) beside or behind
    the table."""
    u = _towards_camera(table_from_cam)
    yaw = float(exact.snap(np.arctan2(u[1], u[0]) + rrng.uniform(-0.17, 0.17)))
    a = exact.snap([np.cos(yaw), np.sin(yaw)])          # table axis towards the camera
    b = np.array([-a[1], a[0]])
    (w0, w1), (d0, d1) = room.room_table_m
    width, depth = float(rrng.uniform(w0, w1)), float(rrng.uniform(d0, d1))
    near = float(rrng.uniform(0.12, 0.25))
    lat = float(rrng.uniform(-0.25, 0.25)) * (width / 2 - 0.15)
    c = a * (near - depth / 2) + b * lat
    drop = float(rrng.uniform(*room.floor_drop_m))
    thick = float(rrng.uniform(0.03, 0.05))
    table_rgb = _rgb(rrng, [0.62, 0.45, 0.30])
    parts = [Part("table", slab([*c, -thick / 2], [depth, width, thick], yaw), table_rgb, "wood")]
    legs = bool(rrng.random() < 0.6)
    if legs:
        s = float(rrng.uniform(0.04, 0.07))
        for sa in (-1, 1):
            for sb in (-1, 1):
                p = c + sa * a * (depth / 2 - s) + sb * b * (width / 2 - s)
                parts.append(Part("leg", slab([*p, -(thick + drop) / 2], [s, s, drop - thick], yaw), table_rgb * 0.7))
    else:                                               # a slab (a counter, a cabinet table)
        inset = float(rrng.uniform(0.03, 0.08))
        parts.append(Part("slab", slab([*c, -(thick + drop) / 2], [depth - 2 * inset, width - 2 * inset, drop - thick],
                                       yaw), _rgb(rrng, [0.8, 0.8, 0.78])))
    front = None
    if not legs:
        front = ("slab front", np.r_[a, 0.0], np.r_[c + a * (depth / 2 - inset), 0.0])
    floor_rgb = _rgb(rrng, [[0.45, 0.42, 0.40], [0.55, 0.38, 0.25], [0.30, 0.32, 0.36]][int(rrng.integers(3))])
    parts.append(Part("floor", slab([0.0, 0.0, -drop - 0.01], [10.0, 10.0, 0.02]), floor_rgb,
                      ("tiles", "wood", "speckle")[int(rrng.integers(3))], float(rrng.uniform(0.08, 0.3))))
    gap = float(rrng.uniform(0.15, 0.8))
    wall_h = 2.5
    back = a * (near - depth - gap)                     # a point on the back wall's face
    wall_rgb = _rgb(rrng, [0.85, 0.84, 0.80], 0.05)
    parts.append(Part("wall", slab([*(back - a * 0.05), -drop + wall_h / 2], [0.1, 8.0, wall_h], yaw), wall_rgb))
    planes = [("floor", np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -drop])),
              ("back wall", np.r_[a, 0.0], np.r_[back, 0.0])]
    if front is not None:
        planes.append(front)
    side = None
    if rrng.random() < 0.5:
        sb = 1.0 if rrng.random() < 0.5 else -1.0
        side = sb * (width / 2 + abs(lat) + float(rrng.uniform(0.3, 1.0)))
        sp = b * side
        parts.append(Part("wall", slab([*(sp + b * sb * 0.05 + a * (near - depth - gap + 4.0)), -drop + wall_h / 2],
                                       [8.0, 0.1, wall_h], yaw), wall_rgb * 0.95))
        planes.append(("side wall", np.r_[-sb * b, 0.0], np.r_[sp, 0.0]))
    furniture = []
    for _ in range(int(rrng.integers(1, 4))):
        fw, fd, fh = rrng.uniform(0.3, 0.8), rrng.uniform(0.3, 0.5), rrng.uniform(0.4, 1.1)
        if rrng.random() < 0.5 and gap > fd + 0.05:     # behind the table, against the wall
            along = near - depth - gap + fd / 2 + 0.01
            across = float(rrng.uniform(-1.0, 1.0)) * (width / 2 + 0.5)
        else:                                           # beside it
            sgn = 1.0 if rrng.random() < 0.5 else -1.0
            across = lat + sgn * (width / 2 + fw / 2 + float(rrng.uniform(0.1, 0.5)))
            along = float(rrng.uniform(near - depth - gap + fd / 2, near - 0.2))
            if side is not None and abs(across) + fw / 2 > abs(side) - 0.02:
                continue
        p = a * along + b * across
        parts.append(Part("furniture", slab([*p, -drop + fh / 2], [fd, fw, fh], yaw),
                          _rgb(rrng, rrng.uniform(0.2, 0.8, 3), 0.02)))
        furniture.append({"xy_m": p.tolist(), "size_m": [float(fd), float(fw), float(fh)],
                          "top_z_m": float(-drop + fh)})
    rec = {"table": {"center_xy_m": c.tolist(), "size_m": [depth, width], "yaw_rad": yaw, "thickness_m": thick,
                     "under": "legs" if legs else "slab"},
           "floor_z_m": -drop, "back_wall_gap_m": gap, "side_wall": side is not None, "furniture": furniture}
    return Layout("room", parts, Rect(c, np.array([depth / 2, width / 2]), yaw), planes, rec)


def tote_layout(rrng) -> Layout:
    """A ``tote``: inner 0.30-0.50 x 0.25-0.38 m, walls 12-25 cm high and 8-15 mm thick, a floor
    10-20 mm thick whose top is the support (z = 0), standing on feet 1-6 cm high on a floor."""
    inner = np.sort(rrng.uniform([0.30, 0.25], [0.50, 0.38]))[::-1].copy()
    h, t = float(rrng.uniform(0.12, 0.25)), float(rrng.uniform(0.008, 0.015))
    ft, feet = float(rrng.uniform(0.010, 0.020)), float(rrng.uniform(0.01, 0.06))
    yaw = float(rrng.uniform(-np.pi, np.pi))
    rgb = _rgb(rrng, [[0.15, 0.30, 0.65], [0.70, 0.20, 0.15], [0.25, 0.25, 0.27], [0.85, 0.65, 0.10]][int(rrng.integers(4))])
    ax, ay = inner / 2
    parts = [Part("tote floor", slab([0.0, 0.0, -ft / 2], [2 * ax + 2 * t, 2 * ay + 2 * t, ft], yaw), rgb)]
    R = exact.rot_z(yaw)[:2, :2]
    for ext, xy in (((2 * ax + 2 * t, t, h + ft), (0.0, ay + t / 2)), ((2 * ax + 2 * t, t, h + ft), (0.0, -ay - t / 2)),
                    ((t, 2 * ay, h + ft), (ax + t / 2, 0.0)), ((t, 2 * ay, h + ft), (-ax - t / 2, 0.0))):
        parts.append(Part("tote wall", slab([*exact.mv(R, np.array(xy)), (h - ft) / 2], ext, yaw), rgb * 0.9))
    for sx in (-1, 1):                                  # feet under the floor
        for sy in (-1, 1):
            p = exact.mv(R, np.array([sx * (ax - 0.02), sy * (ay - 0.02)]))
            parts.append(Part("tote foot", slab([*p, -ft - feet / 2], [0.04, 0.04, feet], yaw), rgb * 0.8))
    under = -ft - feet
    parts.append(Part("floor", slab([0.0, 0.0, under - 0.01], [8.0, 8.0, 0.02]),
                      _rgb(rrng, [0.5, 0.5, 0.5]), "speckle", 0.01))
    planes = [("floor under the tote", np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, under]))]
    for nx, ny, px, py in ((0, -1, 0, ay), (0, 1, 0, -ay), (-1, 0, ax, 0), (1, 0, -ax, 0)):
        planes.append(("tote wall", np.r_[exact.mv(R, np.array([nx, ny])), 0.0], np.r_[exact.mv(R, np.array([px, py])), 0.0]))
    rec = {"tote": {"inner_m": inner.tolist(), "wall_height_m": h, "wall_thickness_m": t, "floor_thickness_m": ft,
                    "feet_m": feet, "yaw_rad": yaw}, "floor_z_m": under}
    return Layout("tote", parts, Rect(np.zeros(2), inner / 2, yaw), planes, rec, max_objects=6)


def shelf_layout(rrng) -> Layout:
    """A ``shelf`` bin: inner width 0.30-0.50 m (x), depth 0.25-0.40 m (y, the back wall at +y),
    height 0.22-0.35 m to the board above; boards 18-25 mm thick; the neighbouring bins left,
    right, above and below are part of the same frame (some hold a distractor box); on half the
    shelves a front lip 1.5-3.5 cm high. The bin's floor is the support (z = 0)."""
    W, D, H = float(rrng.uniform(0.30, 0.50)), float(rrng.uniform(0.25, 0.40)), float(rrng.uniform(0.22, 0.35))
    t = float(rrng.uniform(0.018, 0.025))
    rgb = _rgb(rrng, [[0.75, 0.62, 0.45], [0.85, 0.85, 0.85], [0.35, 0.38, 0.42]][int(rrng.integers(3))])
    parts = []
    front, backy = -D / 2, D / 2
    for j in (-1, 0, 1, 2):                             # boards: under the bin below .. above the bin above
        z = j * (H + t)
        parts.append(Part("shelf board", slab([0.0, 0.0, z - t / 2], [3 * W + 4 * t, D + 0.02, t]), rgb))
    for x in (-1.5 * W - 1.5 * t, -0.5 * W - 0.5 * t, 0.5 * W + 0.5 * t, 1.5 * W + 1.5 * t):   # sides of the bins
        parts.append(Part("shelf side", slab([x, 0.0, 0.5 * H], [t, D + 0.02, 3 * H + 4 * t]), rgb * 0.95))
    parts.append(Part("shelf back", slab([0.0, backy + 0.01, 0.5 * H], [3 * W + 4 * t, 0.02, 3 * H + 4 * t]), rgb * 0.85))
    lip = float(rrng.uniform(0.015, 0.035)) if rrng.random() < 0.5 else 0.0
    if lip > 0:
        for j in (-1, 0, 1):
            parts.append(Part("shelf lip", slab([0.0, front - 0.005, j * (H + t) + lip / 2], [3 * W + 4 * t, 0.01, lip]),
                              rgb * 0.8))
    distractors = []
    for cx in (-(W + t), W + t):                        # the bins beside: maybe a box each
        if rrng.random() < 0.6:
            e = rrng.uniform([0.08, 0.08, 0.06], [min(0.25, W - 0.04), min(0.25, D - 0.04), min(0.2, H - 0.03)])
            p = [cx + float(rrng.uniform(-0.5, 0.5)) * (W - e[0] - 0.02), float(rrng.uniform(-0.5, 0.5)) * (D - e[1] - 0.02),
                 e[2] / 2]
            parts.append(Part("distractor", slab(p, e, float(rrng.uniform(-0.3, 0.3))), _rgb(rrng, rrng.uniform(0.2, 0.9, 3))))
            distractors.append({"center_m": [float(x) for x in p], "size_m": e.tolist()})
    parts.append(Part("floor", slab([0.0, -1.0, -(H + t) - 0.6], [6.0, 6.0, 0.02]), _rgb(rrng, [0.4, 0.4, 0.42])))
    planes = [("shelf back", np.array([0.0, -1.0, 0.0]), np.array([0.0, backy, 0.0])),
              ("board above", np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, H])),
              ("floor of the bin below", np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -(H + t)])),
              ("floor of the bin above", np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, H + t])),
              ("side wall", np.array([1.0, 0.0, 0.0]), np.array([-W / 2, 0.0, 0.0])),
              ("side wall", np.array([-1.0, 0.0, 0.0]), np.array([W / 2, 0.0, 0.0]))]
    rec = {"shelf": {"inner_m": [W, D], "height_m": H, "board_m": t, "lip_m": lip, "neighbour_boxes": distractors}}
    return Layout("shelf", parts, Rect(np.array([0.0, -0.005]), np.array([W / 2, D / 2 - 0.01]), 0.0), planes, rec,
                  max_objects=5, max_height=H - 0.02)


def textured_layout(rrng) -> Layout:
    """A ``textured`` table: one of ``TEXTURES`` in two drawn colours, 3-15 cm features."""
    lay = Layout("textured")
    lay.table_texture = TEXTURES[int(rrng.integers(len(TEXTURES)))]
    lay.table_texture_scale_m = float(rrng.uniform(0.03, 0.15))
    lay.table_rgb2 = rrng.uniform(0.05, 0.95, 3)
    lay.record = {"texture": lay.table_texture, "texture_scale_m": lay.table_texture_scale_m,
                  "second_rgb": lay.table_rgb2.tolist()}
    return lay


# ------------------------------------------------------------------------------------ cameras
def room_camera(kind: str, rng: np.random.Generator, roll_deg: float = 4.0) -> np.ndarray:
    """``table_from_cam`` (4, 4, metres) looking at the table frame's origin for a room kind:
    ``room`` 0.6-1.0 m away, 30-55 deg below the horizon (the floor beyond the table's near edge
    and the wall behind in view); ``tote`` 0.55-0.9 m above the tote floor, within 6 deg of
    straight down, any yaw; ``shelf`` 0.45-0.8 m in front of the bin, 6-20 deg below the
    horizon, within 12 deg of square on."""
    target = np.zeros(3)
    if kind == "room":
        r, el, az = rng.uniform(0.6, 1.0), np.deg2rad(rng.uniform(30.0, 55.0)), rng.uniform(0, 2 * np.pi)
    elif kind == "tote":
        r, el, az = rng.uniform(0.55, 0.9), np.deg2rad(rng.uniform(84.0, 90.0)), rng.uniform(0, 2 * np.pi)
    elif kind == "shelf":
        r, el = rng.uniform(0.45, 0.8), np.deg2rad(rng.uniform(6.0, 20.0))
        az = -np.pi / 2 + np.deg2rad(rng.uniform(-12.0, 12.0))
        target = np.array([0.0, 0.0, 0.03])
    else:
        raise ValueError(f"no room camera for kind {kind!r}")
    horiz = np.array([np.cos(az), np.sin(az), 0.0])
    eye = target + r * np.array([np.cos(el) * horiz[0], np.cos(el) * horiz[1], np.sin(el)])
    T = look_at_cam(eye, target, up=(0.0, 0.0, 1.0) if el < np.deg2rad(89.5) else -horiz)
    roll = np.eye(4)
    roll[:3, :3] = exact.rot_z(np.deg2rad(rng.uniform(-roll_deg, roll_deg)))
    return exact.snap(exact.mm(exact.snap(T), roll))    # the same bits on every machine (synth.exact)


def layout_of(kind: str, table_from_cam, rrng, room: RoomConfig) -> Layout:
    if kind == "room":
        return room_layout(table_from_cam, rrng, room)
    if kind == "tote":
        return tote_layout(rrng)
    if kind == "shelf":
        return shelf_layout(rrng)
    if kind == "textured":
        return textured_layout(rrng)
    return Layout("table")


def light_of(kind: str, table_from_cam, rrng) -> np.ndarray | None:
    """A light direction (table frame, unit, towards the light) for the enclosed kinds: from the
    camera's side and above (a shelf's board and a room's walls would otherwise shade it all);
    None keeps the scene's own draw."""
    if kind not in ("shelf", "room"):
        return None
    u = _towards_camera(table_from_cam)
    az = np.arctan2(u[1], u[0]) + rrng.uniform(-0.8, 0.8)
    el = np.deg2rad(rrng.uniform(25.0, 45.0) if kind == "shelf" else rrng.uniform(45.0, 80.0))
    return exact.snap([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def support_record(kind: str, table_from_cam, layout: Layout) -> dict:
    """``gt.json``'s ``extra.room``: the kind, the support plane (``normal . p + offset = 0`` in
    the camera frame, unit normal towards the camera, metres; in the table frame it is z = 0),
    the room's other planes in the same form, and the layout."""
    cam_from_table = invert_rigid(np.asarray(table_from_cam, dtype=float))
    R, t = cam_from_table[:3, :3], cam_from_table[:3, 3]

    def plane(n, p):
        nc, pc = exact.mv(R, n), exact.mv(R, p) + t
        off = -float(np.einsum("i,i->", nc, pc, optimize=False))
        if off < 0:                                       # the camera (origin) on the + side
            nc, off = -nc, -off
        return {"normal_cam": [float(x) for x in nc], "offset_m": off}

    rec = {"kind": kind, "support": SUPPORT[kind],
           "support_plane": plane(np.array([0.0, 0.0, 1.0]), np.zeros(3)),
           "other_planes": [dict(plane(n, p), what=w) for w, n, p in layout.planes]}
    rec.update(layout.record)
    return rec


# ------------------------------------------------------------------------------------ textures
def pattern(xy: np.ndarray, kind: str, scale: float, phase: float) -> np.ndarray:
    """A texture value (n,) float32 in [0, 1] at points ``xy`` (n, 2) metres: ``checker``,
    ``tiles`` (light tiles, dark grout), ``stripes``, ``marble`` (warped sines), ``speckle``
    (hashed cells), ``wood`` (grain), ``plain`` (1). Evaluated in float64 and put on a 2**-20 grid
    before the float32 result: numpy's float32 sine has a SIMD variant per instruction set whose
    last bits differ, float64's differs far below that grid (``synth.exact``)."""
    x = (xy[:, 0].astype(np.float32) / np.float32(scale) + np.float32(phase)).astype(np.float64)
    y = (xy[:, 1].astype(np.float32) / np.float32(scale) + np.float32(0.37 * phase)).astype(np.float64)
    if kind == "checker":
        v = (np.floor(x) + np.floor(y)) % 2
    elif kind == "tiles":
        fx, fy = x - np.floor(x), y - np.floor(y)
        v = np.where((fx < 0.06) | (fy < 0.06), 0.0, 1.0)
    elif kind == "stripes":
        v = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * (x + 0.3 * y)))
    elif kind == "marble":
        v = 0.5 + 0.5 * np.sin(2 * np.pi * (x + 0.8 * np.sin(1.7 * y) + 0.4 * np.sin(3.1 * x + y)))
    elif kind == "speckle":
        h = np.sin(np.floor(x) * 12.9898 + np.floor(y) * 78.233) * 43758.547
        v = h - np.floor(h)
    elif kind == "wood":
        v = 0.75 + 0.25 * np.sin(2 * np.pi * (x * 8 + 0.3 * np.sin(3 * y)))
    else:
        return np.ones(len(xy), np.float32)
    return (np.round(v * 2.0 ** 20) * 2.0 ** -20).astype(np.float32)


def surface_albedo(layout: Layout, table_rgb: np.ndarray, texture_seed: int, n_objects: int):
    """The albedo function ``render_scene`` takes for what is not an object: ``f(gid (n,), pts
    (n, 3) table frame) -> (n, 3) float32``. With parts, geometry 0 is ``parts[0]`` and geometry
    ``n_objects + k`` is ``parts[k]``, each in its own colour and pattern; without, geometry 0 is
    the wide table, in its wood or the layout's texture."""
    from goalgrasp_data.synth.render import table_texture_lookup

    phase = float(texture_seed % 1000) * 0.013

    def paint(part, k, pts):
        horizontal = part.name in ("floor", "table", "tote floor", "shelf board")
        xy = pts[:, :2] if horizontal else pts[:, 1:3] + pts[:, :1]
        v = pattern(xy, part.texture, part.texture_scale_m, phase + k)
        return part.rgb.astype(np.float32)[None] * (0.8 + 0.2 * v)[:, None]

    def f(gid, pts):
        out = np.empty((len(gid), 3), np.float32)
        t = gid == 0
        if t.any():
            if layout.parts:
                out[t] = paint(layout.parts[0], 0, pts[t])
            elif layout.table_texture is not None:
                v = pattern(pts[t, :2], layout.table_texture, layout.table_texture_scale_m, phase)[:, None]
                out[t] = (v * table_rgb.astype(np.float32)[None] + (1 - v) * layout.table_rgb2.astype(np.float32)[None])
            else:
                out[t] = table_texture_lookup(pts[t, :2], table_rgb, texture_seed)
        for k in range(1, len(layout.parts)):
            s = gid == n_objects + k
            if s.any():
                out[s] = paint(layout.parts[k], k, pts[s])
        return out

    return f


# -------------------------------------------------------------------------------- depth model
def _shift(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """``a`` shifted by (dy, dx) pixels (out[y, x] = a[y - dy, x - dx]), ``fill`` where nothing."""
    out = np.full_like(a, fill)
    H, W = a.shape
    ys, yd = (slice(0, H - dy), slice(dy, H)) if dy >= 0 else (slice(-dy, H), slice(0, H + dy))
    xs, xd = (slice(0, W - dx), slice(dx, W)) if dx >= 0 else (slice(-dx, W), slice(0, W + dx))
    out[yd, xd] = a[ys, xs]
    return out


def apply_depth_noise(depth: np.ndarray, depth_clean: np.ndarray, camera, table_from_cam, meshes,
                      dn: DepthNoise, rrng: np.random.Generator, timings=None) -> tuple[np.ndarray, dict]:
    """Real-sensor artefacts on a rendered depth image (``DepthNoise``).

    depth : (H, W) float32 metres after ``NoiseModel`` (0 = no reading). depth_clean : (H, W)
    exact z-depth (0 = miss). meshes : every (verts (v, 3) table frame, faces) of the scene, for
    the projector's shadows. Returns the new depth (float32; 0 or NaN = no reading) and the pixel
    counts of each artefact (``{"edge_holes": n, "flying": n, "shadow": n, "cropped": n,
    "sparse_dropped": n}``)."""
    H, W = depth.shape
    valid = depth_clean > 0
    far = np.where(valid, depth_clean, np.float32(100.0))
    zmin, zmax = far.copy(), far.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                s = _shift(far, dy, dx, np.float32(100.0))
                np.minimum(zmin, s, out=zmin)
                np.maximum(zmax, s, out=zmax)
    edge = valid & (zmax - zmin > dn.jump_m)              # a discontinuity within one pixel
    out = depth.astype(np.float32).copy()
    counts = {}
    # holes: a band on the far side of each edge
    band = edge.copy()
    for _ in range(max(dn.edge_holes_px - 1, 0)):
        grow = band.copy()
        for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            grow |= _shift(band, dy, dx, False)
        band = grow
    fg_near = zmin
    for _ in range(max(dn.edge_holes_px - 1, 0)):        # the nearest depth within edge_holes_px
        fg_near = np.minimum.reduce([fg_near] + [_shift(fg_near, dy, dx, np.float32(100.0))
                                                 for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1))])
    far_side = band & valid & (far - fg_near > dn.jump_m)
    holes = far_side & (rrng.random((H, W), dtype=np.float32) < dn.edge_hole_prob) & (dn.edge_holes_px > 0)
    out[holes] = 0.0
    counts["edge_holes"] = int(holes.sum())
    # flying pixels: right at an edge, a depth between the two sides
    fly = edge & ~holes & (rrng.random((H, W), dtype=np.float32) < dn.flying_prob)
    frac = rrng.uniform(0.15, 0.85, (H, W)).astype(np.float32)
    zfar = np.where(zmax >= 99.0, zmin + np.float32(0.3), zmax)  # beside a miss: flies 0.3 m back
    out[fly] = (zmin + frac * (zfar - zmin))[fly]
    counts["flying"] = int(fly.sum())
    # projector shadows: what the projector cannot see has no reading
    counts["shadow"] = 0
    if dn.shadow_baseline_m > 0 and valid.any():
        shadow = projector_shadow(depth_clean, camera, table_from_cam, meshes, dn.shadow_baseline_m, timings)
        shadow &= out > 0
        out[shadow] = 0.0
        counts["shadow"] = int(shadow.sum())
    # sparse depth
    counts["sparse_dropped"] = 0
    if dn.sparse_keep < 1.0:
        if dn.sparse_pattern == "lines":
            step = max(int(round(1.0 / dn.sparse_keep)), 1)
            keep = np.zeros((H, W), bool)
            keep[int(rrng.integers(step))::step] = True
        else:
            keep = rrng.random((H, W), dtype=np.float32) < dn.sparse_keep
        drop = ~keep & (out > 0)
        out[~keep] = 0.0
        counts["sparse_dropped"] = int(drop.sum())
    # cropped borders
    lo, hi = dn.crop_px
    top, bottom, left, right = (int(x) for x in rrng.integers(lo, hi + 1, 4))
    crop = np.zeros((H, W), bool)
    crop[:top], crop[H - bottom:], crop[:, :left], crop[:, W - right:] = True, True, True, True
    counts["cropped"] = int(crop.sum())
    counts["crop_px"] = {"top": top, "bottom": bottom, "left": left, "right": right}
    out[crop] = np.float32(np.nan) if dn.crop_value == "nan" else np.float32(0.0)
    return out, counts


def projector_shadow(depth_clean, camera, table_from_cam, meshes, baseline_m: float, timings=None) -> np.ndarray:
    """(H, W) bool: the pixels whose surface point a projector ``baseline_m`` metres along the
    camera's +x axis cannot see (something lies between them), by one Open3D ray cast from the
    projector to every point the camera sees."""
    from goalgrasp_data.synth.render import _cast, _scene, camera_rays

    H, W = depth_clean.shape
    flat = depth_clean.reshape(-1)
    idx = np.flatnonzero(flat > 0)
    rays = camera_rays(camera, table_from_cam, idx // W, idx % W)
    pts = rays[:, :3] + flat[idx, None] * rays[:, 3:]
    T = np.asarray(table_from_cam, dtype=np.float64)
    proj = (T[:3, 3] + baseline_m * T[:3, 0]).astype(np.float32)
    d = pts - proj[None]
    r = np.concatenate([np.broadcast_to(proj, d.shape), d], axis=1).astype(np.float32)
    hit = _cast(_scene(meshes, timings), r, timings)
    length = np.linalg.norm(d, axis=1)
    blocked = hit["t_hit"] * length < length - np.float32(0.003)   # t_hit is in units of |d|
    out = np.zeros(H * W, bool)
    out[idx[blocked]] = True
    return out.reshape(H, W)
