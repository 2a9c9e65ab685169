"""The review stage: rerun recordings of scenes, boxes and grasps (``gg-data review``).
``drawing`` holds the pure geometry (gripper wireframes, colours); ``recording`` the rerun I/O."""
