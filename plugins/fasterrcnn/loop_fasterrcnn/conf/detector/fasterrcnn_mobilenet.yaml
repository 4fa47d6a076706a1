# torchvision Faster R-CNN on MobileNetV3-Large-FPN, fitted to a CPU (docs/detectors.md): the
# frame at its own 480 px short side (the box head pools each part from more cells of the coarse
# FPN maps than at 320 px), the RPN's anchors fitted to the training parts, fewer proposals
# (parts on a table are a few dozen, not COCO's hundreds) and a narrower box head, so that the
# larger frame still trains at 2-3 images/s on a 2-core CPU.
defaults:
  - fasterrcnn
  - _self_

variant: fasterrcnn_mobilenet_v3_large_fpn
min_size: 480
max_size: 640
anchor_sizes: auto
representation_size: 256
box_batch_size_per_image: 128
rpn_pre_nms_top_n_train: 1000
rpn_post_nms_top_n_train: 300
rpn_pre_nms_top_n_test: 300
rpn_post_nms_top_n_test: 100
class_groups: loop
