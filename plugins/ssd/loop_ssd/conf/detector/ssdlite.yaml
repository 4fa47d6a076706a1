# torchvision SSDlite320-MobileNetV3-Large (train with batch_size >= 2).
defaults:
  - ssd
  - _self_

variant: ssdlite320_mobilenet_v3_large
