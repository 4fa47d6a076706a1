"""YOLOv3 (our own PyTorch implementation) for LOOP."""
