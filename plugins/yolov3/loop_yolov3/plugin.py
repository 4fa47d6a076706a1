"""Entry point of the `yolov3` detector plugin (group `loop.plugins`): config and factory."""

from __future__ import annotations

from loop_core.hookspecs import hookimpl

#: Every option of ``detector=yolov3`` with its default (Hydra's ConfigStore node).
CONFIG = {
    "variant": "full",            # full (Darknet-53, YOLOv3's head) | tiny (YOLOv3-tiny)
    "backbone": "darknet",        # darknet (the variant's own) | mobilenet_v2 (torchvision features)
    "width_multiple": 1.0,        # channels of the Darknet backbones and of the head
    "depth_multiple": 1.0,        # residual units of Darknet-53 (tiny: extra convs per stage)
    "strides": [8, 16, 32],       # prediction strides, a subset of 8, 16, 32
    "anchors_per_scale": 3,
    "anchors": None,              # [[w, h], ...] network-input px; null = k-means at fit time
    "input_size": 416,            # long side of the network input (multiple of 32)
    "pretrained": False,          # mobilenet_v2 only: torchvision's ImageNet weights (downloads)
    "backbone_weights": None,     # PATH of a local state dict for the backbone
    "init_weights": None,         # synthetic (the shipped pretraining, loop_yolov3/init_weights.py) | PATH | null
    "score_threshold": 0.01,
    "nms_iou": 0.45,
    "max_detections": 100,
    "class_head": "per_anchor",   # per_anchor (YOLOv3) | shared (class logits once per cell)
    "class_groups": None,         # null | loop (logits shared by a base class's bins and by a bin's classes)
    "multi_label": False,         # eval: one box per class above threshold, not only the best
    "ignore_iou": 0.5,            # loss: unassigned predictions above this IoU are not negatives
    "box_loss": "giou",           # giou | mse (YOLOv3's original)
    "loss_weights": {"box": 2.0, "obj": 1.0, "cls": 1.0, "xy": 0.0},  # xy: centre term (loss.py)
    "kmeans_seed": 0,
}


def build_yolov3(num_classes: int, cfg=None):
    """``factory(num_classes, cfg) -> YOLOv3Detector`` (see ``loop_yolov3.detector``)."""
    from loop_yolov3.detector import YOLOv3Detector
    from loop_core.kit.backbone_weights import load_backbone_weights
    from loop_core.registry import plugin_options

    opts = plugin_options(cfg, CONFIG, "yolov3")
    path = opts.pop("backbone_weights")
    init = opts.pop("init_weights")
    model = YOLOv3Detector(num_classes, **opts)
    model.backbone_is_pretrained = bool(opts["pretrained"] or path)
    if init:
        from loop_yolov3.init_weights import SYNTHETIC, load, synthetic_path

        load(model, synthetic_path(opts["variant"]) if init == SYNTHETIC else init)
    if path:
        if opts["backbone"] == "mobilenet_v2":
            load_backbone_weights(model.backbone.features, path, "mobilenet_v2 features")
        else:
            load_backbone_weights(model.backbone, path, f"darknet ({opts['variant']}) backbone")
    return model


@hookimpl
def loop_register_plugins(registry):
    registry.add("yolov3", build_yolov3, CONFIG, kind="detector")


@hookimpl
def loop_config_dirs():
    """The plugin's presets: ``loop_yolov3/conf/detector/*.yaml`` (package data)."""
    return ["pkg://loop_yolov3.conf"]
