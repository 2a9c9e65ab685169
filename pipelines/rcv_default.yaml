# Recipe of the shipped default RCV model (goalgrasp_data/models/rcv_default): synthetic scenes
# with a seed used for nothing else, their ground-truth label set, and nano YOLO models trained
# from model yamls on CPU, plus the crop classifier of the front boxes (yolov8n-cls, 96 px crops).
# Runs in about 100 minutes on the project's 2-core CPU machine (the front detector, 60 epochs at
# 416 px, about 38 of them, scaled from 23 for 36 epochs; the crop classifier, 30 epochs, about 9).
# Its 60 front epochs (36 before) are over the hour the recipe aimed at; they buy the most of any
# step, and the classifier's 30 (15 before) the most per minute (docs/rcv.md):
#   .venv/bin/python -c "from goalgrasp_data.rcv.train import train_from_recipe as t; \
#     t('pipelines/rcv_default.yaml', 'goalgrasp_data/models/rcv_default', 'rcv_work')"
# Evaluate on held-out scenes (another seed) with `gg-data rcv eval`.
# The label sets also record each class's box sizes (`size_prior`), which the model manifest
# carries and RCV's class vote uses (docs/rcv.md). The shipped manifest's prior was added from
# the same 360 scenes' ground truth after its training (rcv.labels.size_prior).
seed: 7001
scenes: {front: 360, top: 240, side: 240, classify: 360}   # per view: the front detector gains most from more scenes
mix: single=0.3,multi=0.4,occluded=0.3
val_fraction: 0.15
batch: {front: 16, top: 16, side: 16, classify: 64}
epochs: {front: 60, top: 14, side: 14, classify: 30}
detect_conf: 0.05          # front-view threshold the model is validated with (its confidences stay low)
imgsz: {front: 416, top: 256, side: 256, classify: 96}   # 416 px front: thin objects (pens, screws) need the pixels
