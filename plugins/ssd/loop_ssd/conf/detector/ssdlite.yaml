# torchvision SSDlite320-MobileNetV3-Large, its default boxes fitted to the training parts
# (torchvision's smallest is a fifth of the image: larger than most parts on a table), and a logit
# per part and per bin added to each class's (a part's identity learnt from all its bins).
defaults:
  - ssd
  - _self_

variant: ssdlite320_mobilenet_v3_large
box_scales: auto
class_groups: loop
