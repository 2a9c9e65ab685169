# A small catalogue for tests/test_reproducible.py: six of pipelines/categories.yaml's categories
# (copied as they are), enough for every scene kind (an occluder taller than its target, an upright
# container, a curved and a ring object, the symmetric box and can whose equal stable-pose
# probabilities once came out in a kernel-dependent order) and cheap to build templates of.
schema_version: 1.0.0
categories:
  large_box:
    shape_class: box
    mesh: box
    size: {x: [0.051, 0.069], y: [0.134, 0.182], z: [0.178, 0.242]}
    rest: any
    mass: {kg: 0.411, source: "YCB 003_cracker_box, 0.060 x 0.158 x 0.210 m"}
    colours: [[0.80, 0.22, 0.18], [0.20, 0.35, 0.70], [0.90, 0.75, 0.20]]
  small_box:
    shape_class: box
    mesh: box
    size: {x: [0.030, 0.040], y: [0.094, 0.126], z: [0.076, 0.102]}
    rest: any
    mass: {kg: 0.187, source: "YCB 008_pudding_box, 0.035 x 0.110 x 0.089 m"}
    colours: [[0.95, 0.55, 0.15], [0.30, 0.65, 0.35], [0.85, 0.85, 0.85]]
  small_cylinder:
    shape_class: cylinder
    mesh: cylinder
    size: {diameter: [0.056, 0.076], height: [0.086, 0.116]}
    rest: any
    mass: {kg: 0.349, source: "YCB 005_tomato_soup_can, 0.066 x 0.101 m"}
    colours: [[0.70, 0.70, 0.72], [0.95, 0.80, 0.10], [0.25, 0.60, 0.25]]
  mug:
    shape_class: container
    mesh: mug
    size: {diameter: [0.068, 0.092], height: [0.070, 0.094], wall: [0.004, 0.006], handle: [0.030, 0.040]}
    rest: upright
    grasp: {open_top: true, handle: true, wall_m: 0.005}
    mass: {kg: 0.118, source: "YCB 025_mug, 0.080 x 0.082 m"}
    colours: [[0.95, 0.95, 0.92], [0.10, 0.30, 0.60], [0.80, 0.30, 0.20]]
  banana:
    shape_class: curved
    mesh: tube
    size: {length: [0.16, 0.22], diameter: [0.031, 0.041], bend_deg: [95, 125], taper: [1.6, 2.4]}
    rest: any
    mass: {kg: 0.066, source: "YCB 011_banana, 0.036 x 0.190 m"}
    colours: [[0.95, 0.85, 0.25], [0.90, 0.80, 0.30]]
  tape:
    shape_class: ring
    mesh: ring
    size: {outer_diameter: [0.090, 0.120], inner_diameter: [0.070, 0.082], width: [0.041, 0.055]}
    rest: any
    grasp: {inner_ratio: 0.72}
    mass: {density_kg_m3: 900, source: "estimate: paper or film wound tight with adhesive, about paper's density"}
    colours: [[0.75, 0.65, 0.50], [0.30, 0.30, 0.32], [0.85, 0.80, 0.70]]
