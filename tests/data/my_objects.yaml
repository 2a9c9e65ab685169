# A user catalogue of five objects the synthetic catalogue (pipelines/categories.yaml) does not
# have, at sizes unlike its classes: what a user writes for their own objects (same format; see
# the comment at the top of pipelines/categories.yaml). Sizes are YCB objects' where one exists
# (Calli et al., IJRR 2017, the object list at ycbbenchmarks.com), each range about +-10 %.
# Used by tests/test_rcv_train.py and benchmarks/bench_finetune.py.
schema_version: 1.0.0
categories:
  mustard_bottle:
    shape_class: container
    mesh: jar
    size: {diameter: [0.085, 0.100], height: [0.160, 0.190], lid: [0.020, 0.028]}
    rest: upright
    grasp: {lid_ratio: 0.6, lid_m: 0.024}
    colours: [[0.95, 0.85, 0.10]]
  tuna_can:
    shape_class: cylinder
    mesh: cylinder
    size: {diameter: [0.078, 0.092], height: [0.030, 0.037]}
    rest: upright
    colours: [[0.75, 0.75, 0.80], [0.20, 0.30, 0.75]]
  sugar_box:
    shape_class: box
    mesh: box
    size: {x: [0.034, 0.042], y: [0.080, 0.098], z: [0.158, 0.192]}
    rest: any
    colours: [[0.95, 0.95, 0.90], [0.95, 0.70, 0.20]]
  orange:
    shape_class: sphere
    mesh: ellipsoid
    size: {x: [0.088, 0.100], y: [0.088, 0.100], z: [0.084, 0.096]}
    rest: any
    colours: [[0.98, 0.55, 0.05]]
  marker:
    shape_class: tool
    mesh: pen
    size: {diameter: [0.017, 0.021], length: [0.110, 0.130]}
    rest: any
    colours: [[0.10, 0.10, 0.10], [0.80, 0.10, 0.10]]
