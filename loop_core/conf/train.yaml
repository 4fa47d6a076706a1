# `loop train`: train a LOOP model (detector plugin + angle codec) on a labelled dataset.
#   loop train detector=ssd codec.angle_step=20 out=runs/ssd_20
defaults:
  - config
  - detector: yolov3_tiny   # any installed plugin or conf/detector preset (`loop plugins`)
  - train: auto            # cpu (30 epochs cosine over a 12-minute clock), paper, gpu, smoke
  - wrapper: default
  - _self_

out: null                 # checkpoints, history.json, meta.json (default: runs/models/<detector preset>_<angle step>, e.g. runs/models/yolov3_tiny_10)
scenes: null              # scene names to train on (default: every scene whose split is train)
resume: false             # continue a killed run from out/last.ckpt
