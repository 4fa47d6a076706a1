# `loop eval`: score a trained LOOP model or a baseline on held-out scenes (the paper's protocol).
#   loop eval checkpoint=runs/models/yolov3_tiny_10/best.ckpt
#   loop eval method=sift
defaults:
  - config
  - _self_

checkpoint: null          # a checkpoint of `loop train` ...
method: null              # ... or a baseline plugin (sift, bold): fitted on the first frame of each training scene
scenes: null              # scene names (default: the held-out ones, split simple and hard)
out: null                 # folder for results.json, tables and PR figures (default: print only)
iou_threshold: 0.5
score_threshold: 0.0
visibility_threshold: ${oc.select:dataset.visibility_threshold,0.5} # ground truth less visible than this is not counted
every: 1                  # evaluate every n-th frame
self_check: 32            # as loop predict's, on each scene: the pose stage checked on its first N frames, then on every
                          # frame (docs/pose.md); 0: the stage as trained (a LOOP checkpoint only)
wrapper: {}               # override the checkpoint's wrapper options, e.g. +wrapper.nms=per_expanded_class
