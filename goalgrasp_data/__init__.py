"""goalgrasp-data: target-oriented 6-DoF grasp data for your own objects, without grasp labels.

Stages (one subpackage each): ``geometry`` (pure array maths), ``scene`` (containers and
capture I/O), ``synth`` (procedural tabletop scenes), ``rcv`` (3D boxes from 2D detectors),
``grasp`` (dense heuristic grasps, filters, scores), ``dataset`` (HDF5 builds, validate, info,
export, torch loaders), ``review`` (rerun recordings), ``xarm`` (executability on an xArm7,
physics and robot replay), ``cli`` (the ``gg-data`` command).
Frames and units: ``docs/frames.md``. Metres, radians, OpenCV camera frame, transforms
named ``a_from_b`` (4x4 float64, ``p_a = a_from_b @ p_b``).
"""

__version__ = "0.2.0"
