"""Grasp stage: dense heuristic grasps per shape class (paper Alg. 1, Eq. 2-6, Alg. 2).

``generators`` (pure, obj frame) -> ``scene`` (filters, score, grouping; camera frame) ->
``io`` (config and .npz at the edge). The default registry lists the seven generators.
"""

from goalgrasp_data.grasp.generators import GraspConfig, GraspRegistry, ShapeInput, default_registry
from goalgrasp_data.grasp.graspset import GraspSet
from goalgrasp_data.grasp.gripper import GripperSpec
from goalgrasp_data.grasp.scene import ObjectInput, SceneGrasps, scene_grasps

__all__ = ["GraspConfig", "GraspRegistry", "ShapeInput", "default_registry", "GraspSet", "GripperSpec",
           "ObjectInput", "SceneGrasps", "scene_grasps"]
