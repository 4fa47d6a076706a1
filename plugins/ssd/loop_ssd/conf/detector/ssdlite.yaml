# torchvision SSDlite320-MobileNetV3-Large.
defaults:
  - ssd
  - _self_

variant: ssdlite320_mobilenet_v3_large
