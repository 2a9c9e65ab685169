# The category catalogue: each category names its shape class (which grasp generator it gets),
# the procedural mesh that stands in for it in synthetic scenes, and size ranges in metres.
# Sizes centre on DESIGN.md's table (YCB objects where one exists); each range spans about +-15 %.
# The banana's bend (95-125 deg of arc, tapered ends) gives its 0.197 x 0.074 x 0.039 m box.
# A user adds a category here, with no code: give shape_class, mesh and the mesh's size ranges.
#
#   shape_class : box | sphere | cylinder | container | curved | tool | ring
#   mesh        : box | cylinder | ellipsoid | bowl | mug | jar | tube | ring | screw | pen
#   size        : the mesh builder's parameters, each [low, high] (metres, degrees where named _deg)
#   rest        : upright (only resting poses with the object's +z up) | any (all stable poses)
#   colours     : RGB in [0, 1]; one is picked per object and jittered
#   mass        : optional, for the physics replay: {kg: mass at the mid-range size} (the object's mass
#                 scales with its mesh volume) or {density_kg_m3: ...}; source: where the figure comes from.
#                 YCB masses: Calli et al., "Yale-CMU-Berkeley dataset for robotic manipulation research",
#                 IJRR 2017 (the object list at ycbbenchmarks.com)
#   grasp       : optional parameters of the shape class's grasp generator (docs/grasp_generators.md):
#                 open_top (rim grasps), handle, wall_m, lid_ratio, lid_m (containers), inner_ratio (rings)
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
  large_cylinder:
    shape_class: cylinder
    mesh: cylinder
    size: {diameter: [0.064, 0.086], height: [0.212, 0.288]}
    rest: any
    mass: {kg: 0.205, source: "YCB 001_chips_can, 0.075 x 0.250 m"}
    colours: [[0.85, 0.10, 0.12], [0.15, 0.45, 0.80]]
  small_cylinder:
    shape_class: cylinder
    mesh: cylinder
    size: {diameter: [0.056, 0.076], height: [0.086, 0.116]}
    rest: any
    mass: {kg: 0.349, source: "YCB 005_tomato_soup_can, 0.066 x 0.101 m"}
    colours: [[0.70, 0.70, 0.72], [0.95, 0.80, 0.10], [0.25, 0.60, 0.25]]
  bowl:
    shape_class: container
    mesh: bowl
    size: {diameter: [0.135, 0.183], height: [0.045, 0.061], wall: [0.003, 0.005]}
    rest: upright
    grasp: {open_top: true, wall_m: 0.004}
    mass: {kg: 0.147, source: "YCB 024_bowl, 0.159 x 0.053 m"}
    colours: [[0.90, 0.20, 0.20], [0.95, 0.95, 0.92], [0.20, 0.50, 0.75]]
  mug:
    shape_class: container
    mesh: mug
    size: {diameter: [0.068, 0.092], height: [0.070, 0.094], wall: [0.004, 0.006], handle: [0.030, 0.040]}
    rest: upright
    grasp: {open_top: true, handle: true, wall_m: 0.005}
    mass: {kg: 0.118, source: "YCB 025_mug, 0.080 x 0.082 m"}
    colours: [[0.95, 0.95, 0.92], [0.10, 0.30, 0.60], [0.80, 0.30, 0.20]]
  jar:
    shape_class: container
    mesh: jar
    size: {diameter: [0.064, 0.086], height: [0.094, 0.126], lid: [0.015, 0.022]}
    rest: upright
    grasp: {lid_ratio: 0.9, lid_m: 0.015}
    mass: {density_kg_m3: 1000, source: "estimate: a filled jar, glass and contents about as dense as water"}
    colours: [[0.60, 0.35, 0.15], [0.85, 0.70, 0.40]]
  cucumber:
    shape_class: curved
    mesh: tube
    size: {length: [0.21, 0.29], diameter: [0.038, 0.052], bend_deg: [8, 25], taper: [6, 10]}
    rest: any
    mass: {density_kg_m3: 950, source: "estimate: a cucumber is about 95 % water and barely sinks"}
    colours: [[0.20, 0.45, 0.15], [0.25, 0.52, 0.20]]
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
  screw:
    shape_class: tool
    mesh: screw
    size: {diameter: [0.010, 0.014], length: [0.077, 0.103], head_diameter: [0.018, 0.024], head_length: [0.006, 0.010]}
    rest: any
    mass: {density_kg_m3: 7850, source: "steel"}
    colours: [[0.65, 0.65, 0.68], [0.75, 0.65, 0.35]]
  pen:
    shape_class: tool
    mesh: pen
    size: {diameter: [0.010, 0.014], length: [0.125, 0.165]}
    rest: any
    mass: {density_kg_m3: 510, source: "YCB 040_large_marker: 15.8 g over a 0.018 x 0.121 m cylinder"}
    colours: [[0.10, 0.20, 0.70], [0.10, 0.10, 0.10], [0.80, 0.10, 0.10]]
  apple:
    shape_class: sphere
    mesh: ellipsoid
    size: {x: [0.066, 0.084], y: [0.066, 0.084], z: [0.060, 0.078]}
    rest: any
    mass: {kg: 0.068, source: "YCB 013_apple (a plastic replica), 0.075 m"}
    colours: [[0.80, 0.10, 0.10], [0.55, 0.75, 0.20]]
  lemon:
    shape_class: sphere
    mesh: ellipsoid
    size: {x: [0.047, 0.061], y: [0.047, 0.061], z: [0.059, 0.077]}
    rest: any
    mass: {kg: 0.029, source: "YCB 014_lemon (a plastic replica), 0.054 x 0.068 m"}
    colours: [[0.98, 0.90, 0.20]]
  grapefruit:
    shape_class: sphere
    mesh: ellipsoid
    size: {x: [0.105, 0.135], y: [0.105, 0.135], z: [0.095, 0.125]}
    rest: any
    mass: {density_kg_m3: 850, source: "estimate: citrus fruit floats in water"}
    colours: [[0.98, 0.60, 0.25], [0.95, 0.75, 0.35]]
