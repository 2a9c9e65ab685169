"""Scene model (typed containers) and capture I/O (``capture_io``)."""

from goalgrasp_data.scene.model import Camera, ObjectGT, Scene, SceneGT, ShapeClass

__all__ = ["Camera", "ObjectGT", "Scene", "SceneGT", "ShapeClass"]
