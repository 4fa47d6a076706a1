# `loop export checkpoint=runs/models/yolov3_10/best.ckpt out=model.onnx`
# ONNX graph of the detector + <out stem>.loop.json for loop_core.export.postprocess.
defaults:
  - config
  - _self_

checkpoint: ???           # a checkpoint written by `loop train`
out: ???                  # the .onnx file to write
height: 480               # example input size for tracing (H and W stay dynamic in the graph)
width: 640
opset: 17
check: true               # run onnxruntime on a random image and compare with PyTorch
