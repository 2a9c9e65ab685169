"""Physics replay of parallel-jaw grasps in MuJoCo (``sim``): a free-floating xArm Gripper on
the true meshes of synthetic scenes, each part of the model stated and measured
(``tests/test_xarm_sim.py``); convex decompositions of concave meshes (``convex``).

A stage of its own between ``grasp`` and ``dataset``: the dataset build uses it for
physics-verified labels (``sim_verify``), ``xarm``'s ``check-xarm --sim`` for its replay.
"""
