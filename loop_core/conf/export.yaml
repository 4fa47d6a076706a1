# `loop export checkpoint=runs/models/yolov3_tiny_10/best.ckpt out=model.onnx`
# ONNX graph of the detector + <out stem>.loop.json for loop_core.export.postprocess.
defaults:
  - config
  - _self_

checkpoint: ???           # a checkpoint written by `loop train`
out: ???                  # the .onnx file to write
height: 480               # the input size the graph is traced at; yolov3's graph takes any size, another plugin's is
                          # known right at this one only (the sidecar's input_hw: other sizes refused, docs/guide.md)
width: 640
opset: 17
check: true               # run onnxruntime on an image and compare with PyTorch
check_image: null         # the image of that check (a frame with parts); null: a random image
