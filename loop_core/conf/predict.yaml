# `loop predict checkpoint=... images=PATH out=DIR`: oriented predictions of a trained model.
defaults:
  - config
  - _self_

checkpoint: ???           # a checkpoint written by `loop train`
images: ???               # an image, a folder of images, or a video file
out: ???                  # predictions.jsonl, summary.json + rendered/ images
score_threshold: auto     # predictions below this are neither written nor drawn. auto: the threshold
                          # that maximised the F-score on the validation frames when the checkpoint
                          # was written (stored in it by `loop train`); 0 for older checkpoints
handeye: null             # easy_handeye's YAML of the fixed camera (with calibration=): poses in the robot's base frame too
calibration: null         # a file of `loop calibrate`: each part's pose on the table too (mm, degrees)
render: true              # draw OBB, heading arrow, name and score on each image
list_images: true         # print each image's count of parts
batch_size: 4
self_check: 32            # the pose stage checked on the first N images, without labels: a part whose fits
                          # fail far more often than on the validation frames keeps the detector's poses
                          # (docs/pose.md, loop_core.pose.shift); 0: the stage as trained
wrapper: {}               # override the checkpoint's wrapper options, e.g. +wrapper.pose.enabled=false or
                          # +wrapper.pose.on_fail=keep (docs/pose.md); as loop eval's
