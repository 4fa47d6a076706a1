"""Entry point of the `fasterrcnn` detector plugin (group `loop.plugins`): config and factory."""

from __future__ import annotations

from loop_core.hookspecs import hookimpl

#: Every option of ``detector=fasterrcnn`` with its default (Hydra's ConfigStore node).
CONFIG = {
    # fasterrcnn_resnet50_fpn | fasterrcnn_mobilenet_v3_large_fpn | fasterrcnn_mobilenet_v3_large_320_fpn
    "variant": "fasterrcnn_resnet50_fpn",
    "min_size": 480,               # short side after torchvision's resize (its default is 800)
    "max_size": 640,               # long side cap
    "pretrained": False,           # torchvision's ImageNet backbone weights (downloads)
    "trainable_backbone_layers": None,  # with pretrained: stages that train (torchvision's)
    "backbone_weights": None,      # PATH: local state dict of torchvision's resnet50 / mobilenet_v3_large
    "box_batch_size_per_image": 512,  # RoIs sampled per image for the box head's loss
    "class_groups": None,          # loop: a logit per part and per bin added to each class's own
    "representation_size": 1024,   # width of the box head's two fully connected layers (torchvision's 1024)
    "anchor_sizes": None,          # RPN anchors: null = torchvision's | auto = fitted to the training parts | [[px, ...], ...] a row per map
    # torchvision's RPN options (null: its default; proposals kept before / after the RPN's NMS)
    "rpn_pre_nms_top_n_train": None,
    "rpn_post_nms_top_n_train": None,
    "rpn_pre_nms_top_n_test": None,
    "rpn_post_nms_top_n_test": None,
    "rpn_batch_size_per_image": None,
    "rpn_score_thresh": None,
    "score_threshold": 0.01,
    "nms_iou": 0.5,
    "max_detections": 100,
}


def build_fasterrcnn(num_classes: int, cfg=None):
    """``factory(num_classes, cfg) -> FasterRCNNDetector`` (see ``loop_fasterrcnn.detector``)."""
    from loop_fasterrcnn.detector import FasterRCNNDetector
    from loop_core.registry import plugin_options
    from loop_core.kit.backbone_weights import load_backbone_weights_in_order

    opts = plugin_options(cfg, CONFIG, "fasterrcnn")
    path = opts.pop("backbone_weights")
    rpn = {k: opts.pop(k) for k in list(opts) if k.startswith("rpn_")}
    model = FasterRCNNDetector(num_classes, rpn_options=rpn, **opts)
    model.backbone_is_pretrained = bool(opts["pretrained"] or path)
    if path:
        load_backbone_weights_in_order(model.feature_extractor, path, model.variant)
    return model


@hookimpl
def loop_register_plugins(registry):
    registry.add("fasterrcnn", build_fasterrcnn, CONFIG, kind="detector")


@hookimpl
def loop_config_dirs():
    """The plugin's presets: ``loop_fasterrcnn/conf/detector/*.yaml`` (package data)."""
    return ["pkg://loop_fasterrcnn.conf"]
