# YOLOv3-tiny sized for a CPU: LOOP's default detector (`loop train`, `make demo`).
# Stride 8 and 16 predictions at a 416 px long side (a 640x480 frame's 60-150 px parts become
# 39-98 px: 5-12 cells of stride 8), one class vector per cell (432 expanded classes for LOOP_10
# would make a per-anchor head ~3x wider). Anchors: k-means on the training AABBs at fit time.
# 416 rather than 320: in 6-minute demo runs it scored 0.865 / 0.614 mAP on the held-out
# Simple / Hard scenes against 0.807 / 0.538 at 320 (docs/detectors.md).
# It starts from the shipped pretraining on LOOP's corpus of procedural parts on every table kind
# (init_weights: synthetic, loop_yolov3/init_weights.py; rebuilt by `make pretrained-weights`):
# the backbone, the neck and the box/objectness rows; the class rows start fresh, nothing is
# frozen. init_weights=null starts from random weights.
defaults:
  - yolov3
  - _self_

variant: tiny
width_multiple: 0.5
strides: [8, 16]
input_size: 416
class_head: shared
init_weights: synthetic
class_groups: loop   # logits shared by a part's bins and by a bin's parts: faster early epochs
