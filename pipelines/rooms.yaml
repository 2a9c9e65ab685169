# A small mixed dataset of renders that have what real rooms have (docs/synth.md, "Rooms"): a
# table seen with the floor 0.6-0.8 m under it, walls and furniture beyond it; totes seen straight
# down; shelf bins seen horizontally; textured tables; and the default tabletop, all with the
# depth a real sensor gives (holes and flying pixels at edges, projector shadows, cropped borders).
# Ground truth: the objects on the support only (furniture and objects beyond a room's table are
# not objects of the dataset); gt.json extra.room records the support plane of every scene.
#   gg-data build-dataset --pipeline pipelines/rooms.yaml --out rooms_ds
schema_version: "1.0"
name: rooms
seed: 0
source:
  kind: synth
  scenes: 10
  mix: {single: 1, multi: 2}
  multi_objects: [2, 4]
  room:
    kinds: {table: 1, room: 3, tote: 2, shelf: 2, textured: 2}
    depth_noise: true
boxes: rcv
model: null                 # null: the shipped RCV model (goalgrasp_data/models/rcv_default)
grasp_config: grasp.yaml    # relative to this file
store:
  rejected: true
  gt_boxes: true
  quality: true
  images: true
  compression: lzf
  image_compression: gzip   # rgb and depth, lossless: under half the bytes of none (docs/dataset.md)
  shard_mb: 64
splits:
  fractions: {train: 0.6, val: 0.2, test: 0.2}
  novel_categories: []
