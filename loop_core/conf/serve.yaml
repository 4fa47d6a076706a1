# `loop serve checkpoint=runs/mine/best.ckpt [calibration=calibration.yaml] [source=0]`
# An HTTP service of a trained model's poses (POST /predict, GET /health, GET /metrics) and, with a
# source, a live page (GET /) fed over WebSocket (/stream). See docs/cell.md.
defaults:
  - config
  - _self_

checkpoint: ???           # a checkpoint written by `loop train`
handeye: null             # easy_handeye's YAML of the fixed camera (with calibration=): poses in the robot's base frame too
calibration: null         # a file of `loop calibrate`: each part's table pose in mm too
source: null              # camera index (0), video file, image folder, rtsp://... or genicam://[DEVICE]: the live page's frames
genicam:                  # a source=genicam://[DEVICE|SERIAL] industrial camera through harvesters (docs/cell.md)
  cti: null               # its GenTL producer's .cti file, or a list (null: those in GENICAM_GENTL64_PATH's folders)
  pixel_format: null      # the camera's PixelFormat set before it starts (e.g. Mono8, BayerRG8; null: as it is)
  timeout_s: 10           # no frame for this long: the stream stops and says why
fps: 15                   # the rate a file or folder source is read at (a camera sets its own)
loop_video: false         # start a file source again at its end
host: 127.0.0.1           # any other address needs a token
port: 8000
token: null               # clients send 'Authorization: Bearer <token>' (the page: ?token=)
score_threshold: auto     # as loop predict's: auto is the checkpoint's validation threshold
max_bytes: 20000000       # the largest image body accepted (413 over it)
max_pixels: 40000000      # the largest image (width x height) accepted (413 over it)
max_waiting: 8            # requests that may wait for the model; more get 503 at once
wrapper: {}               # override the checkpoint's wrapper options, as loop predict's: +wrapper.views=[] runs the
                          # detector on each image alone, 4x faster than with its three quarter turns, where the
                          # training's views check kept them (docs/codec.md)
self_check: true          # the pose stage checked on the images served, as loop predict's: a part whose fits fail
                          # far more often than on the validation frames keeps the detector's poses from then on
                          # (/health's pose_stage_off_here; docs/pose.md); false: the stage as trained
