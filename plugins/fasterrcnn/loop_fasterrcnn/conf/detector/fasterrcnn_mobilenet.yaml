# torchvision Faster R-CNN on MobileNetV3-Large-FPN, at the frame's own 480 px short side.
defaults:
  - fasterrcnn
  - _self_

variant: fasterrcnn_mobilenet_v3_large_fpn
min_size: 480
max_size: 640
