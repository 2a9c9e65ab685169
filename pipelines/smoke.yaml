# A tiny dataset for tests and the README demo: a few synthetic scenes of each type, RCV boxes
# from the shipped model, every candidate grasp stored. Builds in well under a minute on 2 cores.
#   gg-data build-dataset --pipeline pipelines/smoke.yaml --out smoke_ds
schema_version: "1.0"
name: smoke
seed: 0
source:
  kind: synth
  scenes: 6
  mix: {single: 1, multi: 1, occluded: 1}
  multi_objects: [2, 4]
boxes: rcv
model: null                 # null: the shipped RCV model (goalgrasp_data/models/rcv_default)
grasp_config: grasp.yaml    # relative to this file
store:
  rejected: true
  gt_boxes: true
  quality: true
  images: true
  compression: lzf           # everything but rgb and depth
  image_compression: gzip   # rgb and depth, lossless: under half the bytes of none (docs/dataset.md)
  shard_mb: 8               # small, so even this build makes more than one shard
splits:
  fractions: {train: 0.6, val: 0.2, test: 0.2}
  novel_categories: []
