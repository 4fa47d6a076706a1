"""torchvision SSD300-VGG16 and SSDlite320-MobileNetV3 for LOOP."""
