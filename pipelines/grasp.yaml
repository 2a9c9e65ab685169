# Grasp generation defaults (paper Sec. III, DESIGN.md "Starting parameters").
# Units in the key names: _m metres, _rad radians.
gripper:                    # UFactory xArm Gripper (stroke 0-84 mm)
  name: xarm_gripper
  stroke_m: [0.0, 0.084]
  w_max_m: 0.080            # Eq. 4
  finger_depth_m: 0.03      # gd, Alg. 1
  finger_length_m: 0.05
  finger_width_m: 0.02
  finger_thickness_m: 0.01
  palm_depth_m: 0.03
  palm_height_m: 0.06
  height_m: 0.02            # GraspNet's "height" field
grasp:
  samples: 20               # Alg. 1's N, points per sampling trajectory
  tilt_rad: 0.7853981634    # Alg. 1: random rotation about Y in [-pi/4, pi/4]
  th0: 1.05                 # Eq. 2
  th1_m: 0.015              # Eq. 3
  th2_m: 0.03               # Eq. 5
  alpha: 0.5                # Eq. 6
  min_points: 60
  clearance_m: 0.012
  box_clearance_m: 0.012    # beyond the paper (0: Alg. 1's width, the box's exact extent): room for a box fitted to seen faces
  rim_width_m: 0.022
  rim_depth_m: 0.012
  rim_tilt_rad: 0.2
  gripper_filters: true     # beyond the paper: the gripper model vs the table and other boxes
  table_clearance_m: 0.001
  line_tilt_rad: 0.4        # curved / tool grasps: tilt about the centreline
  # beyond the paper, with the depth image (grasp.observed; docs/grasp_generators.md)
  observed_filters: true    # observed_collision (bit 64) and observed_empty (bit 128)
  observed_margin_m: 0.0    # gripper parts vs observed points above the table (measured: 2 mm refused good rim grasps)
  observed_min_points: 5    # points (3 mm cubes) in the parts to refuse: grazing-angle depth noise scatters single points
  approach_sweep_m: 0.05    # pre-grasp distance: the fingers and palm sweep this far along the approach
  empty_min_points: 5       # target points needed between the pads
  unseen_tol_m: 0.005       # finger samples this far in front of the observed depth are known free
  refine_openings: true     # widen openings to the target points between the pads (+ clearance_m)
  fingertip_max_mu: 0.4     # round bodies wider than w_max: fingertip grasps only where the contacts hold at this friction
