"""Physics replay of grasps in MuJoCo (``gg-data check-xarm --sim``) for synthetic scenes.

The scene's meshes are regenerated from the dataset's pipeline (scene i depends only on the
dataset seed and i) and set on a table (frame = table frame, z up, metres). Each part of the model
is stated here and measured by a test in ``tests/test_xarm_sim.py`` (docs/xarm.md, "Physics replay"):

- **Grip.** Each finger is a slide joint pushed by a constant-force motor (``grip_force_n`` per
  pad, normal to it) against a viscous damper (``grip_force_n / close_speed_m_s``): it closes at
  ``close_speed_m_s`` until it touches, then presses with exactly the stated force (the damper
  carries no force at rest). While the hand approaches, a force-limited position servo holds the
  fingers open. The xArm Gripper's rated grip is 30 N (UFactory datasheet); we read it as the sum
  over both jaws (the VDI 2740 convention), 15 N per pad.
- **Friction.** Pads 0.7 (MuJoCo Menagerie ``ufactory_xarm7/hand.xml``, ``pad_box1``; its second pad
  0.6), with priority over the object's, so the pad's value rules a pad contact. Objects and table 0.5.
- **Mass.** Each object's mass is its mesh volume (the true, watertight mesh) times its category's
  density from the catalogue (``Category.density_kg_m3``: YCB masses where the category is a YCB
  object); the inertia is the true mesh's, not its hull's.
- **Shape.** MuJoCo collides a mesh through its convex hull; a concave mesh (bowl, mug, tape,
  banana, screw) is a set of convex parts from CoACD instead (``convex``, cached on disk).
- **Settle.** The objects first rest ``settle_s`` with the hand far away; every episode starts
  from that state (``settle_move_m`` says how far each object moved while settling).
- **Episode.** The hand (a mocap-welded free body: the arm is ``checks``'s job) starts at the
  pre-grasp, 10 cm back along the approach, fingers open 8 mm past the grasp width; it moves straight
  in (smooth, zero velocity at both ends), closes, lifts 10 cm and holds.
- **Held** when, at the end of the hold, the target has risen at least ``HELD_RISE_M`` and touches
  both fingers. A failure gets one ``outcome`` (``OUTCOMES``), decided by the first test it fails.

``SimConfig.legacy()`` is the model before these parts (a position servo for the grip, mu 0.4,
500 kg/m^3 over MuJoCo's hull volume, hulls, no settle, linear motions), kept to measure them.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from goalgrasp_data.geometry.transforms import invert_rigid
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.synth import exact

LIFT_M = 0.10
HELD_RISE_M = 0.08
PREGRASP_M = 0.10                # the checks' pre-grasp distance (CheckConfig.pregrasp_m)
OPEN_MARGIN_M = 0.008            # fingers open this much past half the grasp width, each
DT = 0.002
#: stiff contacts: with MuJoCo's default softness (solref 0.02) a 15 N pinch on a 75 g object
#: let the fingers sink through it (measured: they met in the middle of a 5 cm box). Menagerie's
#: pads use 0.004, but at our 2 ms step (0.004 = 2 steps, MuJoCo's lower limit) a 15 N pinch rang
#: at +-5 N; 0.008 holds 15.00 N steady with 0.2 mm penetration (tests/test_xarm_sim.py)
SOLREF = "0.008 1"
SOLIMP = "0.95 0.99 0.001"
TORSION_M = 0.005                # torsional friction (m): about a pad contact patch's radius
#: failure classes, in the order they are tested (the first that applies is reported)
OUTCOMES = ("held", "unstable", "pushed_on_approach", "rolled_before_contact", "missed", "squeezed_out",
            "finger_on_hull", "grip_below_weight", "pivot_on_lift", "slipped")
MOVED_M = 0.01                   # a displacement that counts as moved (pushed, squeezed out, rolled)
HULL_GAP_M = 0.003               # a finger contact this far outside the true surface rests on a hull
PIVOT_DEG = 15.0
GRIP_COS = 0.5                   # a pad contact pinches when its normal is within 60 deg of the closing axis


@dataclass(frozen=True)
class SimConfig:
    """The replay's physics (SI units). Defaults are the model stated in the module docstring."""

    grip: str = "force"                 # "force": constant force + damper; "position": kp servo to 0 (legacy)
    grip_force_n: float = 15.0          # per pad, normal to it
    close_speed_m_s: float = 0.04       # per finger while closing freely (our choice: the stroke in ~1 s)
    pad_friction: float = 0.7           # MuJoCo Menagerie ufactory_xarm7/hand.xml pad_box1
    object_friction: float = 0.5
    finger_mass_kg: float = 0.082       # Menagerie hand.xml: outer knuckle 33.6 g + finger 48.3 g
    mass: str = "catalogue"             # "catalogue": true volume x category density; "hull": 500 kg/m^3 (legacy)
    decompose: bool = True              # convex parts for concave meshes (else one hull)
    settle_s: float = 0.5
    profile: str = "smooth"             # "smooth": 3s^2 - 2s^3 (zero end velocities); "linear" (legacy)
    approach_s: float = 0.6
    lift_s: float = 0.6
    hold_s: float = 0.5
    close_s: float | None = None        # None: the free-closing time from the open width plus 0.25 s
    solref: str = SOLREF                # contact softness (pads, objects, table)

    @classmethod
    def legacy(cls) -> SimConfig:
        """The replay before its physics was stated part by part (kept to measure the parts)."""
        return cls(grip="position", pad_friction=0.4, object_friction=0.4, finger_mass_kg=0.01, mass="hull",
                   decompose=False, settle_s=0.0, profile="linear", approach_s=0.4, lift_s=0.5, hold_s=0.3,
                   close_s=0.4, solref="0.004 1")

    def with_(self, **kw) -> SimConfig:
        return replace(self, **kw)


@dataclass
class SimObject:
    """One object: its true mesh ``V`` (k, 3) / ``F`` (f, 3) in its object frame (metres), the
    collision parts (vertex arrays, object frame), mass (kg), centre of mass (object frame) and
    inertia (3, 3) about it (kg m^2); ``mass_kg`` None lets MuJoCo compute it (legacy)."""

    V: np.ndarray
    F: np.ndarray
    parts: list
    mass_kg: float | None = None
    com: np.ndarray | None = None
    inertia: np.ndarray | None = None
    mass_source: str = ""


def make_objects(meshes_obj: list[tuple[np.ndarray, np.ndarray]], densities: list[tuple[float, str]] | None,
                 cfg: SimConfig, stats: dict | None = None) -> list[SimObject]:
    """``SimObject``s from meshes (object frame, metres) and (density kg/m^3, source) per object."""
    import trimesh

    from goalgrasp_data.physics.convex import convex_parts

    out = []
    for i, (V, F) in enumerate(meshes_obj):          # per object: its own mesh and mass
        V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
        parts = convex_parts(V, F, stats) if cfg.decompose else [V]
        if cfg.mass == "hull" or densities is None:
            out.append(SimObject(V, F, parts, mass_source="MuJoCo hull volume x 500 kg/m^3"))
            continue
        rho, src = densities[i]
        m = trimesh.Trimesh(V, F, process=False)
        vol = abs(float(m.volume))
        out.append(SimObject(V, F, parts, rho * vol, np.asarray(m.center_mass, float),
                             np.asarray(m.moment_inertia, float) * rho * np.sign(m.volume), src))
    return out


def _verts(V: np.ndarray) -> str:
    return " ".join(f"{x:.6f}" for x in np.asarray(V).reshape(-1))


def scene_mjcf(objects: list[SimObject], gripper: GripperSpec, cfg: SimConfig | None = None) -> str:
    """MJCF: table, one free body per object (its parts, object frame), the floating gripper.
    Geoms of object i are named ``o{i}_{k}``; the finger pads ``pad_l`` / ``pad_r``."""
    cfg = cfg or SimConfig()
    g = gripper
    con = f'solref="{cfg.solref}" solimp="{SOLIMP}"'
    fo = f'friction="{cfg.object_friction} {TORSION_M} 0.0001"'
    assets, bodies = [], []
    for i, o in enumerate(objects):                  # per object, then per convex part
        if len(o.parts) == 1 and o.parts[0] is o.V and o.mass_kg is None:
            f = " ".join(str(int(x)) for x in o.F.reshape(-1))
            assets.append(f'<mesh name="m{i}_0" vertex="{_verts(o.V)}" face="{f}"/>')
        else:
            assets.extend(f'<mesh name="m{i}_{k}" vertex="{_verts(P)}" inertia="shell"/>' for k, P in enumerate(o.parts))
        if o.mass_kg is None:
            inertial, dens = "", ' density="500"'
        else:
            Ii = o.inertia
            inertial = (f'<inertial pos="{_verts(o.com)}" mass="{o.mass_kg:.6f}" fullinertia="{Ii[0, 0]:.4e} {Ii[1, 1]:.4e} '
                        f'{Ii[2, 2]:.4e} {Ii[0, 1]:.4e} {Ii[0, 2]:.4e} {Ii[1, 2]:.4e}"/>')
            dens = ""
        geoms = "".join(f'<geom name="o{i}_{k}" type="mesh" mesh="m{i}_{k}"{dens} condim="4" {fo} {con}/>'
                        for k in range(len(o.parts)))
        bodies.append(f'<body name="obj{i}"><freejoint name="free{i}"/>{inertial}{geoms}</body>')
    L, t, fw = g.finger_length_m, g.finger_thickness_m, g.finger_width_m
    half_max = g.stroke_m[1] / 2
    fp = f'friction="{cfg.pad_friction} {TORSION_M} 0.0001" priority="1" condim="4"'
    if cfg.grip == "force":
        fmass = f'mass="{cfg.finger_mass_kg}"'
        damp = cfg.grip_force_n / cfg.close_speed_m_s
        joint_extra = f'damping="{damp:.3f}" armature="0.001"'
        F = cfg.grip_force_n
        act = (f'<position name="hold_l" joint="jl" kp="2000" forcerange="-{F} {F}"/>'
               f'<position name="hold_r" joint="jr" kp="2000" forcerange="-{F} {F}"/>'
               f'<motor name="grip_l" joint="jl" ctrlrange="-{F} 0" forcerange="-{F} {F}"/>'
               f'<motor name="grip_r" joint="jr" ctrlrange="-{F} 0" forcerange="-{F} {F}"/>')
    else:
        fmass, joint_extra = 'density="1000"', ""
        F = cfg.grip_force_n
        act = (f'<position name="hold_l" joint="jl" kp="300" forcerange="-{F} {F}" ctrlrange="0 0.05"/>'
               f'<position name="hold_r" joint="jr" kp="300" forcerange="-{F} {F}" ctrlrange="0 0.05"/>')
    hand = (f'<body name="hand"><freejoint name="hand_free"/>'
            f'<geom name="palm" type="box" pos="{-L - g.palm_depth_m / 2} 0 0" size="{g.palm_depth_m / 2} {half_max + t} '
            f'{g.palm_height_m / 2}" density="1000" {con}/>'
            f'<body name="left"><joint name="jl" type="slide" axis="0 1 0" range="0 {half_max}" {joint_extra}/>'
            f'<geom name="pad_l" type="box" pos="{-L / 2} {t / 2} 0" size="{L / 2} {t / 2} {fw / 2}" {fp} {con} {fmass}/></body>'
            f'<body name="right"><joint name="jr" type="slide" axis="0 -1 0" range="0 {half_max}" {joint_extra}/>'
            f'<geom name="pad_r" type="box" pos="{-L / 2} {-t / 2} 0" size="{L / 2} {t / 2} {fw / 2}" {fp} {con} {fmass}/></body>'
            f'</body>')
    integ = ' integrator="implicitfast"' if cfg.grip == "force" else ""
    return (f'<mujoco model="grasp_replay"><compiler angle="radian"/>'
            f'<option timestep="{DT}" gravity="0 0 -9.81" cone="elliptic" impratio="10"{integ}/>'
            f'<asset>{"".join(assets)}</asset><worldbody>'
            f'<geom name="table" type="box" pos="0 0 -0.02" size="2 2 0.02" {fo} {con}/>'
            f'{"".join(bodies)}<body name="target" mocap="true"/>{hand}</worldbody>'
            f'<equality><weld body1="target" body2="hand" solref="0.01 1"/></equality>'
            f'<actuator>{act}</actuator></mujoco>')


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def _rot_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.einsum("ij,ij->", Ra, Rb, optimize=False) - 1) / 2      # trace(Ra^T Rb), no BLAS
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


class GraspSim:
    """One scene's model; ``run(table_from_hand, width, target)`` replays one grasp.
    ``table_from_hand`` (4, 4): hand frame at the fingertips (X approach, Y closing), table frame,
    metres. ``objects``: ``SimObject``s, or (V, F) meshes in their object frames (then masses come
    from ``densities`` [(kg/m^3, source)] or, without them, the legacy hull mass)."""

    FAR_M = 1.0                                    # hand height above the table while objects settle

    def __init__(self, objects, poses_table_from_obj, gripper: GripperSpec, cfg: SimConfig | None = None,
                 densities=None, stats: dict | None = None):
        import mujoco

        # MuJoCo's warnings would go to MUJOCO_LOG.TXT in the working folder; we read them from
        # the data's warning counters instead (an unstable episode is reported as such)
        mujoco.set_mju_user_warning(lambda msg: None)
        self.cfg = cfg = cfg or SimConfig()
        if objects and not isinstance(objects[0], SimObject):
            objects = make_objects(objects, densities, cfg, stats)
        self.objects = objects
        self.mj = mujoco
        self.m = mujoco.MjModel.from_xml_string(scene_mjcf(objects, gripper, cfg))
        self.d = mujoco.MjData(self.m)
        self.poses = [np.asarray(P, float) for P in poses_table_from_obj]
        self.gripper = gripper
        m = self.m
        nid = lambda kind, name: mujoco.mj_name2id(m, kind, name)          # noqa: E731
        self.hand = nid(mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.obj_ids = [nid(mujoco.mjtObj.mjOBJ_BODY, f"obj{i}") for i in range(len(self.poses))]
        self.pads = (nid(mujoco.mjtObj.mjOBJ_GEOM, "pad_l"), nid(mujoco.mjtObj.mjOBJ_GEOM, "pad_r"))
        self.hand_geoms = np.array([nid(mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("palm", "pad_l", "pad_r")])
        self.geom_obj = np.full(m.ngeom, -1)              # object index of each geom (-1: not an object)
        body_to_obj = {b: i for i, b in enumerate(self.obj_ids)}
        for gi in range(m.ngeom):
            self.geom_obj[gi] = body_to_obj.get(int(m.geom_bodyid[gi]), -1)
        self.jadr = {j: m.jnt_qposadr[nid(mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ("jl", "jr")}
        self.jvadr = {j: m.jnt_dofadr[nid(mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ("jl", "jr")}
        self.act = {n: nid(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in ("hold_l", "hold_r", "grip_l", "grip_r")}
        self.hold_gain = {n: (m.actuator_gainprm[a, 0], m.actuator_biasprm[a, 1])
                          for n, a in self.act.items() if n.startswith("hold")}
        self.masses = np.array([m.body_mass[b] for b in self.obj_ids])
        self.settled_qpos, self.settle_move_m = self._settle()

    # -- state helpers ------------------------------------------------------------------------
    def _set_free(self, joint: str, P: np.ndarray, qpos=None):
        qpos = self.d.qpos if qpos is None else qpos
        j = self.mj.mj_name2id(self.m, self.mj.mjtObj.mjOBJ_JOINT, joint)
        a = self.m.jnt_qposadr[j]
        qpos[a:a + 3] = P[:3, 3]
        qpos[a + 3:a + 7] = _quat_wxyz(P[:3, :3])

    def _hold_servo(self, on: bool):
        for n, (kp, kb) in self.hold_gain.items():
            a = self.act[n]
            self.m.actuator_gainprm[a, 0] = kp if on else 0.0
            self.m.actuator_biasprm[a, 1] = kb if on else 0.0

    def _place(self, hand_pose: np.ndarray, half: float, qpos_objects=None):
        mj, m, d = self.mj, self.m, self.d
        mj.mj_resetData(m, d)
        self._hold_servo(True)
        if qpos_objects is not None:
            d.qpos[:] = qpos_objects
        else:
            for i, P in enumerate(self.poses):
                self._set_free(f"free{i}", P)
        self._set_free("hand_free", hand_pose)
        for j in ("jl", "jr"):
            d.qpos[self.jadr[j]] = half
        d.ctrl[:] = 0.0
        d.ctrl[self.act["hold_l"]] = d.ctrl[self.act["hold_r"]] = half
        d.mocap_quat[0] = _quat_wxyz(hand_pose[:3, :3])
        d.mocap_pos[0] = hand_pose[:3, 3]
        mj.mj_forward(m, d)

    def _settle(self):
        """Let the objects come to rest with the hand out of the way; (qpos, distance each moved)."""
        far = np.eye(4)
        far[2, 3] = self.FAR_M
        self._place(far, self.gripper.stroke_m[1] / 2)
        p0 = np.array([self.d.xpos[b] for b in self.obj_ids]).reshape(-1, 3)
        for _ in range(int(round(self.cfg.settle_s / DT))):   # simulation steps (time), not grasps
            self.mj.mj_step(self.m, self.d)
        p1 = np.array([self.d.xpos[b] for b in self.obj_ids]).reshape(-1, 3)
        q = self.d.qpos.copy()
        return q, np.linalg.norm(p1 - p0, axis=1) if len(p0) else np.zeros(0)

    def _contacts(self):
        """(geom1, geom2) of the active contacts, arrays."""
        n = self.d.ncon
        c = self.d.contact
        return np.asarray(c.geom1[:n]), np.asarray(c.geom2[:n])

    def _touching(self, target: int) -> tuple[bool, bool, float, float, list]:
        """Whether each pad pinches the target (a contact whose normal is within 60 degrees of
        the closing axis), their normal forces (N) and the contact points (table frame)."""
        mj, m, d = self.mj, self.m, self.d
        f = np.zeros(6)
        force = [0.0, 0.0]
        pts = []
        Y = d.xmat[self.hand].reshape(3, 3)[:, 1]       # the closing axis
        for k in range(d.ncon):                       # the few active contacts of this instant
            c = d.contact[k]
            g1, g2 = int(c.geom1), int(c.geom2)
            if abs(float(np.einsum("i,i->", np.asarray(c.frame[:3]), Y, optimize=False))) < GRIP_COS:
                continue                              # a fingertip on top of it, not a pinch
            for side, pad in enumerate(self.pads):
                if (g1 == pad and self.geom_obj[g2] == target) or (g2 == pad and self.geom_obj[g1] == target):
                    mj.mj_contactForce(m, d, k, f)
                    force[side] += float(f[0])
                    pts.append(np.array(c.pos))
        return force[0] > 0, force[1] > 0, force[0], force[1], pts

    def _touched_by_hand(self) -> np.ndarray:
        """Object indices the hand touches now."""
        g1, g2 = self._contacts()
        h1, h2 = np.isin(g1, self.hand_geoms), np.isin(g2, self.hand_geoms)
        return np.unique(np.concatenate([self.geom_obj[g2[h1]], self.geom_obj[g1[h2]]]))

    def _body_T(self, b: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.d.xmat[b].reshape(3, 3)
        T[:3, 3] = self.d.xpos[b]
        return T

    # -- one episode --------------------------------------------------------------------------
    def run(self, table_from_hand: np.ndarray, width: float, target: int, trace: bool = False) -> dict:
        """Replay one grasp on object ``target``; returns held, outcome and the measurements
        (lengths metres, forces newtons, masses kg). ``trace``: also ``trace`` = arrays sampled
        every 5 steps: ``t`` (s), ``phase`` (0 approach, 1 close, 2 lift, 3 hold), ``finger_v``
        (n, 2) closing speeds (m/s), ``pad_force`` (n, 2) pad normal forces on the target (N),
        ``target_pos`` (n, 3) table frame."""
        mj, m, d, cfg = self.mj, self.m, self.d, self.cfg
        X = table_from_hand[:3, 0]
        start = table_from_hand.copy()
        start[:3, 3] -= X * PREGRASP_M
        half = min(width / 2 + OPEN_MARGIN_M, self.gripper.stroke_m[1] / 2)
        self._place(start, half, self.settled_qpos if cfg.settle_s > 0 else None)
        tb = self.obj_ids[target]
        p_start = np.array([d.xpos[b] for b in self.obj_ids]).reshape(-1, 3)
        z0 = float(d.xpos[tb, 2])
        touched = np.zeros(len(self.obj_ids), bool)
        state = {"moved_before_touch": 0.0, "phase": 0}
        log = {"t": [], "phase": [], "finger_v": [], "pad_force": [], "target_pos": []}

        def move(p0, p1, seconds):
            n = max(int(round(seconds / DT)), 1)
            for k in range(n):                         # simulation steps (time), not grasps
                s = (k + 1) / n
                if cfg.profile == "smooth":
                    s = s * s * (3 - 2 * s)
                d.mocap_pos[0] = p0 + (p1 - p0) * s
                mj.mj_step(m, d)
                if k % 5 == 4:
                    hit = self._touched_by_hand()
                    if not touched[target]:
                        state["moved_before_touch"] = max(state["moved_before_touch"],
                                                          exact.norm(d.xpos[tb] - p_start[target]))
                    touched[hit[hit >= 0]] = True
                    if trace:
                        f = self._touching(target)
                        log["t"].append(float(d.time))
                        log["phase"].append(state["phase"])
                        log["finger_v"].append([-float(d.qvel[self.jvadr[j]]) for j in ("jl", "jr")])
                        log["pad_force"].append([f[2], f[3]])
                        log["target_pos"].append(d.xpos[tb].copy())

        p_grasp = table_from_hand[:3, 3]
        move(start[:3, 3], p_grasp, cfg.approach_s)
        p_app = d.xpos[tb].copy()
        state["phase"] = 1
        if cfg.grip == "force":
            self._hold_servo(False)
            d.ctrl[self.act["grip_l"]] = d.ctrl[self.act["grip_r"]] = -cfg.grip_force_n
            close_s = cfg.close_s if cfg.close_s is not None else half / cfg.close_speed_m_s + 0.25
        else:
            d.ctrl[self.act["hold_l"]] = d.ctrl[self.act["hold_r"]] = 0.0
            close_s = cfg.close_s
        move(p_grasp, p_grasp, close_s)
        tl, tr, fl, fr, pts = self._touching(target)
        p_close = d.xpos[tb].copy()
        hand_from_obj_closed = exact.mm(invert_rigid(self._body_T(self.hand)), self._body_T(tb))
        lift = p_grasp + np.array([0, 0, LIFT_M])
        state["phase"] = 2
        move(p_grasp, lift, cfg.lift_s)
        state["phase"] = 3
        move(lift, lift, cfg.hold_s)
        z1 = float(d.xpos[tb, 2])
        el, er, _, _, _ = self._touching(target)
        hand_from_obj_end = exact.mm(invert_rigid(self._body_T(self.hand)), self._body_T(tb))
        gap = float(sum(d.qpos[self.jadr[j]] for j in ("jl", "jr")))
        rise = z1 - z0
        p_end = np.array([d.xpos[b] for b in self.obj_ids]).reshape(-1, 3)
        others = np.flatnonzero((np.arange(len(self.obj_ids)) != target) & ~touched)
        out = {"rise_m": round(rise, 4), "final_gap_m": round(gap, 4), "grip_force_n": round(min(fl, fr), 3),
               "mass_kg": round(float(self.masses[target]), 4),
               "untouched_move_m": round(float(np.linalg.norm(p_end[others] - p_start[others], axis=1).max()), 4)
               if len(others) else None}
        held = bool(rise >= HELD_RISE_M and el and er)
        if d.warning[mj.mjtWarning.mjWARN_BADQACC].number > 0:
            outcome = "unstable"
            held = False
        elif held:
            outcome = "held"
        elif exact.norm(p_app - p_start[target]) > MOVED_M:
            outcome = "pushed_on_approach" if touched[target] or state["moved_before_touch"] <= MOVED_M \
                else "rolled_before_contact"
        elif not (tl and tr):
            outcome = "squeezed_out" if exact.norm(p_close - p_app) > MOVED_M else "missed"
        elif self._on_hull(target, pts):
            outcome = "finger_on_hull"
        elif 2 * self._mu() * min(fl, fr) < self.masses[target] * 9.81:
            outcome = "grip_below_weight"
        elif _rot_angle_deg(hand_from_obj_closed[:3, :3], hand_from_obj_end[:3, :3]) > PIVOT_DEG:
            outcome = "pivot_on_lift"
        else:
            outcome = "slipped"
        out["held"] = held
        out["outcome"] = outcome
        if trace:
            out["trace"] = {k: np.asarray(v) for k, v in log.items()}
        return out

    def _mu(self) -> float:
        return max(self.cfg.pad_friction, self.cfg.object_friction)

    def _on_hull(self, target: int, pts: list) -> bool:
        """Whether a pad contact on the target lies more than ``HULL_GAP_M`` outside its true mesh
        (the finger rests on a hull or a part that fills a cavity)."""
        if not pts:
            return False
        import open3d as o3d

        o = self.objects[target]
        P = exact.transform(invert_rigid(self._body_T(self.obj_ids[target])), np.asarray(pts))
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(o3d.core.Tensor(np.asarray(o.V, np.float32)), o3d.core.Tensor(np.asarray(o.F, np.uint32)))
        sd = rs.compute_signed_distance(o3d.core.Tensor(P.astype(np.float32))).numpy()   # > 0 outside
        return bool((sd > HULL_GAP_M).any())



def _replay_catalogue(reader, raw: dict, path=None):
    """The catalogue a physics replay regenerates a synthetic dataset's meshes from: ``path``, or
    the shipped one where the dataset's pipeline named no ``source.catalogue``. Refused
    (``ConfigError``) where the pipeline named one and none is given, or where the file's sha256
    (``versions.catalogue_sha256``, datasets from 0.2 on) or its classes and shape classes
    (``catalogue`` record, older datasets) differ from what the dataset recorded: replaying with
    other meshes would judge every grasp on objects that were never in the scene."""
    import hashlib

    from goalgrasp_data.errors import ConfigError
    from goalgrasp_data.synth.catalogue import DEFAULT_CATALOGUE, load_catalogue

    where = getattr(reader, "root", None) or "the dataset"
    named = raw.get("source", {}).get("catalogue")
    if path is None and named:
        raise ConfigError(f"{where}: its pipeline built the scenes from the catalogue {named!r} (source.catalogue); "
                          "the physics replay regenerates the meshes from it: pass --catalogue FILE (that file)")
    file = Path(path) if path is not None else Path(DEFAULT_CATALOGUE)
    cat = load_catalogue(file)
    attrs = reader.root_attrs
    versions = json.loads(attrs["versions"]) if "versions" in attrs else {}
    if versions.get("catalogue_sha256"):
        got = hashlib.sha256(file.read_bytes()).hexdigest()
        if got != versions["catalogue_sha256"]:
            raise ConfigError(f"{where}: built from a catalogue with sha256 {versions['catalogue_sha256'][:12]}..., "
                              f"not {file} ({got[:12]}...): the physics replay needs the catalogue the scenes were "
                              "made from (--catalogue FILE)")
    elif "catalogue" in attrs:
        rec = json.loads(attrs["catalogue"])
        if rec.get("sha256") and rec["sha256"] != cat.record()["sha256"]:
            raise ConfigError(f"{where}: built from a catalogue of other classes than {file} (classes "
                              f"{rec.get('classes')}): the physics replay needs the catalogue the scenes were made "
                              "from (--catalogue FILE)")
    return cat


class SceneReplayer:
    """Replays the checked grasps of synthetic dataset scenes (meshes regenerated from the
    dataset's pipeline). Records get ``sim`` = {held, outcome, rise_m, ...} or a reason."""

    def __init__(self, reader, cfg: SimConfig | None = None, catalogue=None):
        """``catalogue``: the catalogue file the dataset was built from (``source.catalogue`` of its
        pipeline, which a dataset stores relative to a pipeline folder it does not know); default:
        the shipped catalogue where the pipeline named none. The meshes are regenerated from it, so
        it is checked against what the dataset recorded before any scene is replayed
        (``ConfigError`` naming the file and what to pass)."""
        self.raw = json.loads(reader.root_attrs["pipeline"])
        self.cfg = cfg or SimConfig()
        self.stats: dict = {}
        self.settle: list[dict] = []
        if self.raw.get("source", {}).get("kind") == "synth":
            self._cat = _replay_catalogue(reader, self.raw, catalogue)

    def _meshes(self, index: int):
        from goalgrasp_data.synth.source import synth_config_of
        from goalgrasp_data.synth.compose import make_scene

        return make_scene(self.catalogue, synth_config_of(self.raw["source"]), int(self.raw["seed"]), index)

    @property
    def catalogue(self):
        if not hasattr(self, "_cat"):
            from goalgrasp_data.synth.catalogue import load_catalogue

            self._cat = load_catalogue()
        return self._cat


    def scene_sim(self, attrs: dict, a: dict, gripper: GripperSpec):
        """(GraspSim, gt objects) of a dataset scene, or (None, reason)."""
        if self.raw["source"]["kind"] != "synth" or "gt_objects/object_id" not in a:
            return None, "physics replay needs a synthetic scene (known meshes)"
        scene, meshes = self._meshes(int(attrs["index"]))
        objs = scene.gt.objects
        if len(objs) != len(a["gt_objects/object_id"]):
            return None, "the regenerated scene differs from the stored one"
        dens = [self.catalogue[o.category].density_kg_m3() for o in objs]
        sim = GraspSim([(np.asarray(meshes[o.mesh].vertices), np.asarray(meshes[o.mesh].faces)) for o in objs],
                       [o.table_from_obj for o in objs], gripper, self.cfg, densities=dens, stats=self.stats)
        return sim, objs

    def run(self, scene_id: str, attrs: dict, a: dict, records: list[dict], gripper: GripperSpec):
        sim, objs = self.scene_sim(attrs, a, gripper)
        if sim is None:
            for r in records:
                r["sim"] = {"held": False, "skipped": objs}
            return
        self.settle.extend({"scene_id": scene_id, "category": o.category, "move_m": round(float(mv), 5)}
                           for o, mv in zip(objs, sim.settle_move_m, strict=True))
        T = a["camera/table_from_cam"]
        gi = a["objects/gt_index"]
        # the paper protocol's tasks: every object of single / multi scenes, the hidden target of occluded ones
        is_t = np.asarray(a.get("gt_objects/is_target", np.zeros(len(objs), bool)), bool)
        occluded = attrs.get("mix") == "occluded"
        task = ["occluded" if is_t[k] else None for k in range(len(objs))] if occluded else ["visible"] * len(objs)
        for r in records:                              # one physics episode per checked grasp
            j = int(gi[r["object_index"]])
            if j < 0:
                r["sim"] = {"held": False, "skipped": "the detection matches no ground-truth object"}
                continue
            r["sim"] = sim.run(hand_pose(T, a["grasps/pose"][r["grasp"]], a["grasps/depth"][r["grasp"]]),
                               float(a["grasps/width"][r["grasp"]]), j)
            r["sim"]["target"] = j
            r["sim"]["task"] = task[j]
            if "grasps/quality/success" in a:
                r["sim"]["analytic_success"] = bool(a["grasps/quality/success"][r["grasp"]])

    def config(self) -> dict:
        return asdict(self.cfg)


def hand_pose(table_from_cam: np.ndarray, cam_from_grasp: np.ndarray, depth: float) -> np.ndarray:
    """``table_from_hand`` (4, 4, metres): the grasp frame moved ``depth`` along its approach X
    to the fingertips (the replay's hand frame)."""
    # einsum, not BLAS: the same hand pose (and so the same episode) on every CPU (synth.exact)
    G = exact.mm(table_from_cam, cam_from_grasp)
    H = G.copy()
    H[:3, 3] = G[:3, 3] + G[:3, 0] * float(depth)
    return H
