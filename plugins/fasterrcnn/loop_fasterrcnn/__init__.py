"""torchvision Faster R-CNN (ResNet50-FPN, MobileNetV3-320-FPN) for LOOP."""
