# A user catalogue: your own objects, in the same format as pipelines/categories.yaml.
# Pass it with --catalogue to gg-data label / grasps / rcv detect / rcv labels / rcv train /
# build-dataset, or name it in a pipeline's source.catalogue (docs/your_own_objects.md).
#
# Only shape_class is required; everything else is optional:
#   shape_class : box | sphere | cylinder | container | curved | tool | ring  (picks the grasp generator)
#   grasp       : parameters of that generator (docs/grasp_generators.md): open_top, handle, wall_m,
#                 lid_ratio, lid_m (containers), inner_ratio (rings)
#   box_size_m  : the object's 3D box size range in metres, {low: [l, m, s], high: [l, m, s]}, each
#                 three side lengths sorted large to small (longest side first; the object's pose does
#                 not matter), low <= high side by side. RCV's class vote uses it in place of the sizes
#                 of the labelled boxes (docs/rcv.md "Size prior").
#   mass        : {kg: ...} or {density_kg_m3: ...}, optional source (physics replay)
#   colours     : RGB triples in [0, 1] (synthetic scenes)
#   mesh, size  : a procedural stand-in (pipelines/categories.yaml's header lists the meshes and their
#                 size parameters). Needed only to make synthetic scenes of the class (gg-data synth,
#                 a pipeline with a synthetic source); a catalogue of real objects can leave them out.
#   rest        : upright | any (synthetic scenes)
#
# These six classes are YCB objects (Calli et al., IJRR 2017; sizes and masses from the object list
# at ycbbenchmarks.com) that the synthetic catalogue does not have. Their stand-in meshes are sized
# apart from the synthetic classes, so that scenes of them can test a detector trained on them.
schema_version: 1.0.0
categories:
  mustard_bottle:
    shape_class: cylinder
    mesh: jar
    size: {diameter: [0.052, 0.062], height: [0.175, 0.205], lid: [0.025, 0.032]}
    box_size_m: {low: [0.175, 0.052, 0.052], high: [0.205, 0.062, 0.062]}
    rest: upright
    mass: {kg: 0.603, source: "YCB 006_mustard_bottle, 0.058 x 0.095 x 0.190 m"}
    colours: [[0.95, 0.80, 0.10]]
  sugar_box:
    shape_class: box
    mesh: box
    size: {x: [0.034, 0.042], y: [0.080, 0.098], z: [0.160, 0.190]}
    box_size_m: {low: [0.160, 0.080, 0.034], high: [0.190, 0.098, 0.042]}
    rest: any
    mass: {kg: 0.514, source: "YCB 004_sugar_box, 0.038 x 0.089 x 0.175 m"}
    colours: [[0.95, 0.92, 0.80], [0.85, 0.75, 0.30]]
  tuna_can:
    shape_class: cylinder
    mesh: cylinder
    size: {diameter: [0.080, 0.090], height: [0.030, 0.037]}
    box_size_m: {low: [0.080, 0.080, 0.030], high: [0.090, 0.090, 0.037]}
    rest: upright
    mass: {kg: 0.171, source: "YCB 007_tuna_fish_can, 0.085 x 0.033 m"}
    colours: [[0.75, 0.75, 0.78], [0.20, 0.35, 0.65]]
  orange:
    shape_class: sphere
    mesh: ellipsoid
    size: {x: [0.085, 0.094], y: [0.085, 0.094], z: [0.082, 0.090]}
    box_size_m: {low: [0.085, 0.085, 0.082], high: [0.094, 0.094, 0.090]}
    rest: any
    mass: {density_kg_m3: 850, source: "estimate: citrus fruit floats in water"}
    colours: [[0.98, 0.55, 0.10]]
  marker:
    shape_class: tool
    mesh: pen
    size: {diameter: [0.017, 0.020], length: [0.110, 0.130]}
    box_size_m: {low: [0.110, 0.017, 0.017], high: [0.130, 0.020, 0.020]}
    rest: any
    mass: {kg: 0.0158, source: "YCB 040_large_marker, 0.018 x 0.121 m"}
    colours: [[0.10, 0.10, 0.10], [0.80, 0.10, 0.10]]
  drill:
    shape_class: tool
    mesh: screw
    size: {diameter: [0.040, 0.048], length: [0.170, 0.195], head_diameter: [0.060, 0.070], head_length: [0.050, 0.060]}
    box_size_m: {low: [0.170, 0.060, 0.060], high: [0.195, 0.070, 0.070]}
    rest: any
    mass: {kg: 0.895, source: "YCB 035_power_drill, 0.184 x 0.187 x 0.057 m"}
    colours: [[0.15, 0.15, 0.15], [0.10, 0.40, 0.60]]
