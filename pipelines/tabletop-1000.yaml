# The paper's 3D-TABLETOP-OBJECT dataset in composition (GoalGrasp Sec. IV, V): 1000 tabletop
# scenes of the 15 categories (pipelines/categories.yaml) - single objects, multi-object scenes of
# up to 8 objects (paper Sec. VI-C, "a maximum of 8 objects") and scenes whose target is about half
# hidden (Sec. VI-D, "approximately 50%") - with 3D boxes from the shipped RCV model and dense
# heuristic grasps (Alg. 2). The paper does not give the split of scene types; we use 30/40/30.
#   gg-data build-dataset --pipeline pipelines/tabletop-1000.yaml --out tabletop-1000 --workers 2
schema_version: "1.0"
name: tabletop-1000
description: 3D-TABLETOP-OBJECT composition, synthetic, RCV boxes, dense heuristic grasps.
seed: 1000
source:
  kind: synth
  scenes: 1000
  mix: {single: 0.3, multi: 0.4, occluded: 0.3}
  multi_objects: [2, 8]
boxes: rcv
model: null
grasp_config: grasp.yaml
store:
  rejected: true            # candidates that a filter rejected, flagged, for discriminators
  gt_boxes: true
  quality: true             # analytic quality of every candidate against the true meshes
  images: true
  compression: lzf           # everything but rgb and depth
  image_compression: gzip   # rgb and depth, lossless: under half the bytes of none (docs/dataset.md)
  shard_mb: 512
splits:
  fractions: {train: 0.8, val: 0.1, test: 0.1}
  novel_categories: []      # e.g. [jar, lemon]: scenes holding them form the 'novel' split
