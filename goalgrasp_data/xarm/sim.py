"""Physics replay of grasps in MuJoCo (``gg-data check-xarm --sim``) for synthetic scenes.

The scene's meshes are regenerated from the dataset's pipeline (scene i depends only on the
dataset seed and i) and set on a table (frame = table frame, z up, metres). A free-floating xArm
Gripper is driven through a mocap weld: it starts at the pre-grasp (10 cm back along the
approach) with the fingers open past the grasp width, moves straight in, closes the fingers
with a force limit, and lifts 10 cm. The grasp holds when the target rose with the hand
(at least 8 cm) and is still between the fingers.

Limits (documented in docs/xarm.md): MuJoCo collides mesh geoms through their convex hulls,
so cavities (mug, bowl, jar mouth, tape hole) are closed; the arm is not simulated (its
kinematics and collisions are ``checks``'s job); friction 0.4 (the analytic quality's mu).
"""

from __future__ import annotations

import json

import numpy as np

from goalgrasp_data.grasp.gripper import GripperSpec

FRICTION = 0.4
FINGER_FORCE_N = 15.0          # per finger; the xArm Gripper's rated grip is 30 N (UFactory datasheet)
LIFT_M = 0.10
HELD_RISE_M = 0.08
DT = 0.002
DENSITY = 500.0                # kg/m^3, a light household object
#: stiff contacts: with MuJoCo's default softness (solref 0.02) a 15 N pinch on a 75 g object
#: let the fingers sink through it (measured: they met in the middle of a 5 cm box)
CONTACT = 'condim="4" solref="0.004 1" solimp="0.95 0.99 0.001"'


def _mesh_xml(i: int, V: np.ndarray, F: np.ndarray) -> str:
    v = " ".join(f"{x:.6f}" for x in V.reshape(-1))
    f = " ".join(str(int(x)) for x in F.reshape(-1))
    return f'<mesh name="m{i}" vertex="{v}" face="{f}"/>'


def scene_mjcf(meshes_obj: list[tuple[np.ndarray, np.ndarray]], gripper: GripperSpec) -> str:
    """MJCF: table, one free body per object (mesh in its object frame), the floating gripper."""
    g = gripper
    assets = "".join(_mesh_xml(i, V, F) for i, (V, F) in enumerate(meshes_obj))
    objs = "".join(f'<body name="obj{i}"><freejoint name="free{i}"/>'
                   f'<geom type="mesh" mesh="m{i}" density="{DENSITY}" friction="{FRICTION} 0.005 0.0001" '
                   f'{CONTACT}/></body>' for i in range(len(meshes_obj)))
    L, t, fw = g.finger_length_m, g.finger_thickness_m, g.finger_width_m
    hand = (f'<body name="hand"><freejoint name="hand_free"/>'
            f'<geom type="box" pos="{-L - g.palm_depth_m / 2} 0 0" size="{g.palm_depth_m / 2} {g.stroke_m[1] / 2 + t} '
            f'{g.palm_height_m / 2}" density="1000"/>'
            f'<body name="left"><joint name="jl" type="slide" axis="0 1 0" range="0 {g.stroke_m[1] / 2}"/>'
            f'<geom type="box" pos="{-L / 2} {t / 2} 0" size="{L / 2} {t / 2} {fw / 2}" friction="{FRICTION} 0.005 0.0001" '
            f'{CONTACT} density="1000"/></body>'
            f'<body name="right"><joint name="jr" type="slide" axis="0 -1 0" range="0 {g.stroke_m[1] / 2}"/>'
            f'<geom type="box" pos="{-L / 2} {-t / 2} 0" size="{L / 2} {t / 2} {fw / 2}" friction="{FRICTION} 0.005 0.0001" '
            f'{CONTACT} density="1000"/></body></body>')
    return (f'<mujoco model="grasp_replay"><compiler angle="radian"/>'
            f'<option timestep="{DT}" gravity="0 0 -9.81" cone="elliptic" impratio="10"/>'
            f'<asset>{assets}</asset><worldbody>'
            f'<geom name="table" type="box" pos="0 0 -0.02" size="2 2 0.02" friction="{FRICTION} 0.005 0.0001"/>'
            f'{objs}<body name="target" mocap="true"/>{hand}</worldbody>'
            f'<equality><weld body1="target" body2="hand" solref="0.01 1"/></equality>'
            f'<actuator><position joint="jl" kp="300" forcerange="-{FINGER_FORCE_N} {FINGER_FORCE_N}" ctrlrange="0 0.05"/>'
            f'<position joint="jr" kp="300" forcerange="-{FINGER_FORCE_N} {FINGER_FORCE_N}" ctrlrange="0 0.05"/>'
            f'</actuator></mujoco>')


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


class GraspSim:
    """One scene's model; ``run(table_from_hand, width, target)`` replays one grasp.
    ``table_from_hand`` (4, 4): hand frame at the fingertips (X approach, Y closing), metres."""

    def __init__(self, meshes_obj, poses_table_from_obj, gripper: GripperSpec):
        import mujoco

        # MuJoCo's warnings would go to MUJOCO_LOG.TXT in the working folder; we read them from
        # the data's warning counters instead (an unstable episode is reported as such)
        mujoco.set_mju_user_warning(lambda msg: None)
        self.mj = mujoco
        self.m = mujoco.MjModel.from_xml_string(scene_mjcf(meshes_obj, gripper))
        self.d = mujoco.MjData(self.m)
        self.poses = [np.asarray(P, float) for P in poses_table_from_obj]
        self.gripper = gripper
        self.hand = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.obj_ids = [mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}") for i in range(len(self.poses))]

    def _set_free(self, joint: str, P: np.ndarray):
        j = self.mj.mj_name2id(self.m, self.mj.mjtObj.mjOBJ_JOINT, joint)
        a = self.m.jnt_qposadr[j]
        self.d.qpos[a:a + 3] = P[:3, 3]
        self.d.qpos[a + 3:a + 7] = _quat_wxyz(P[:3, :3])

    def run(self, table_from_hand: np.ndarray, width: float, target: int) -> dict:
        mj, m, d = self.mj, self.m, self.d
        mj.mj_resetData(m, d)
        for i, P in enumerate(self.poses):
            self._set_free(f"free{i}", P)
        X = table_from_hand[:3, 0]
        start = table_from_hand.copy()
        start[:3, 3] -= X * 0.10
        self._set_free("hand_free", start)
        half = min(width / 2 + 0.008, self.gripper.stroke_m[1] / 2)
        for jn in ("jl", "jr"):
            d.qpos[m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, jn)]] = half
        d.ctrl[:] = half
        q_hand = _quat_wxyz(table_from_hand[:3, :3])
        d.mocap_quat[0] = q_hand
        d.mocap_pos[0] = start[:3, 3]
        mj.mj_forward(m, d)
        z0 = d.xpos[self.obj_ids[target], 2]

        def move(p0, p1, seconds):
            n = int(seconds / DT)
            for k in range(n):                         # simulation steps (time), not grasps
                d.mocap_pos[0] = p0 + (p1 - p0) * (k + 1) / n
                mj.mj_step(m, d)

        p_grasp = table_from_hand[:3, 3]
        move(start[:3, 3], p_grasp, 0.4)
        d.ctrl[:] = 0.0
        move(p_grasp, p_grasp, 0.4)
        lift = p_grasp + np.array([0, 0, LIFT_M])
        move(p_grasp, lift, 0.5)
        move(lift, lift, 0.3)
        z1 = d.xpos[self.obj_ids[target], 2]
        if d.warning[mj.mjtWarning.mjWARN_BADQACC].number > 0:
            return {"held": False, "skipped": "the simulation went unstable (MuJoCo reset it)"}
        gap = sum(d.qpos[m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, j)]] for j in ("jl", "jr"))
        rise = float(z1 - z0)
        return {"held": bool(rise >= HELD_RISE_M and gap > 1e-3), "rise_m": round(rise, 4),
                "final_gap_m": round(float(gap), 4)}


class SceneReplayer:
    """Replays the checked grasps of synthetic dataset scenes (meshes regenerated from the
    dataset's pipeline). Records get ``sim`` = {held, rise_m, final_gap_m} or a reason."""

    def __init__(self, reader):
        self.raw = json.loads(reader.root_attrs["pipeline"])

    def _meshes(self, index: int):
        from goalgrasp_data.dataset.build import synth_config_of
        from goalgrasp_data.synth.catalogue import load_catalogue
        from goalgrasp_data.synth.compose import make_scene

        return make_scene(load_catalogue(), synth_config_of(self.raw["source"]), int(self.raw["seed"]), index)

    def run(self, scene_id: str, attrs: dict, a: dict, records: list[dict], gripper: GripperSpec):
        if self.raw["source"]["kind"] != "synth" or "gt_objects/object_id" not in a:
            for r in records:
                r["sim"] = {"held": False, "skipped": "physics replay needs a synthetic scene (known meshes)"}
            return
        scene, meshes = self._meshes(int(attrs["index"]))
        objs = scene.gt.objects
        if len(objs) != len(a["gt_objects/object_id"]):
            for r in records:
                r["sim"] = {"held": False, "skipped": "the regenerated scene differs from the stored one"}
            return
        sim = GraspSim([(np.asarray(meshes[o.mesh].vertices), np.asarray(meshes[o.mesh].faces)) for o in objs],
                       [o.table_from_obj for o in objs], gripper)
        T = a["camera/table_from_cam"]
        gi = a["objects/gt_index"]
        for r in records:                              # one physics episode per checked grasp
            j = int(gi[r["object_index"]])
            if j < 0:
                r["sim"] = {"held": False, "skipped": "the detection matches no ground-truth object"}
                continue
            G = T @ a["grasps/pose"][r["grasp"]].astype(np.float64)
            H = G.copy()
            H[:3, 3] = G[:3, 3] + G[:3, 0] * float(a["grasps/depth"][r["grasp"]])
            r["sim"] = sim.run(H, float(a["grasps/width"][r["grasp"]]), j)
