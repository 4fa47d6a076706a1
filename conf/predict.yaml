# `loop predict checkpoint=... images=PATH out=DIR`: oriented predictions of a trained model.
defaults:
  - config
  - _self_

checkpoint: ???           # a checkpoint written by `loop train`
images: ???               # an image, a folder of images, or a video file
out: ???                  # predictions.jsonl + rendered/ images
score_threshold: 0.3      # predictions below this are neither written nor drawn
render: true              # draw OBB, heading arrow, name and score on each image
batch_size: 4
