# torchvision Faster R-CNN on MobileNetV3-Large-FPN, fitted to a CPU (docs/detectors.md): the
# frame at 320 px short side, the RPN's anchors fitted to the training parts, fewer proposals
# (parts on a table are a few dozen, not COCO's hundreds) and a narrower box head.
defaults:
  - fasterrcnn
  - _self_

variant: fasterrcnn_mobilenet_v3_large_fpn
min_size: 320
max_size: 427
anchor_sizes: auto
representation_size: 256
box_batch_size_per_image: 128
rpn_pre_nms_top_n_train: 1000
rpn_post_nms_top_n_train: 300
rpn_pre_nms_top_n_test: 300
rpn_post_nms_top_n_test: 100
class_groups: loop
