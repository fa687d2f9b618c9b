"""fluorokin's reconstruction engine: numpy arrays and small dataclasses in, numpy out.

No file formats, no UI, no global state. See ``sessions`` for files and ``viewer``
for the browser application.
"""

from .camera import Camera, Distortion, jointtrack_camera
from .mesh import MeshError, SurfaceMesh
from .pose import Pose, interpolate_poses, pose_distance

__all__ = [
    "Camera", "Distortion", "jointtrack_camera", "MeshError", "SurfaceMesh",
    "Pose", "interpolate_poses", "pose_distance",
]
