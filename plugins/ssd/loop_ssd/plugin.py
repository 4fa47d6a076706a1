"""Entry point of the `ssd` detector plugin (group `loop.plugins`): config and factory."""

from __future__ import annotations

from loop_core.hookspecs import hookimpl

#: Every option of ``detector=ssd`` with its default (Hydra's ConfigStore node).
CONFIG = {
    "variant": "ssd300_vgg16",     # ssd300_vgg16 | ssdlite320_mobilenet_v3_large
    "input_size": None,            # null = native (300 / 320); only SSDlite takes other sizes
    "pretrained": False,           # torchvision's ImageNet backbone weights (downloads)
    "backbone_weights": None,      # PATH: local state dict of torchvision's vgg16 / mobilenet_v3_large
    "box_scales": None,            # default boxes: null = torchvision's | auto = fitted to the training parts | [s_1, ..., s_L+1]
    "class_groups": None,          # loop: a logit per part and per bin added to each class's (the core's groupings)
    "score_threshold": 0.01,
    "nms_iou": 0.45,
    "max_detections": 100,
    "topk_candidates": 400,
}


def build_ssd(num_classes: int, cfg=None):
    """``factory(num_classes, cfg) -> SSDDetector`` (see ``loop_ssd.detector``)."""
    from loop_ssd.detector import SSDDetector
    from loop_core.registry import plugin_options
    from loop_core.kit.backbone_weights import BackboneWeightsError, load_backbone_weights_in_order

    opts = plugin_options(cfg, CONFIG, "ssd")
    path = opts.pop("backbone_weights")
    model = SSDDetector(num_classes, **opts)
    model.backbone_is_pretrained = bool(opts["pretrained"] or path)
    if path:
        try:
            load_backbone_weights_in_order(model.model.backbone, path, model.variant,
                                           skip=("scale_weight",))
        except BackboneWeightsError as exc:
            if model.variant.startswith("ssdlite") and not opts["pretrained"]:
                raise BackboneWeightsError(
                    f"{exc} Note: without weights_backbone torchvision builds SSDlite's "
                    "MobileNetV3 with the reduced tail (half-width last stage), which ImageNet "
                    "weights of the full network do not fit.") from exc
            raise
    return model


@hookimpl
def loop_register_plugins(registry):
    registry.add("ssd", build_ssd, CONFIG, kind="detector")


@hookimpl
def loop_config_dirs():
    """The plugin's presets: ``loop_ssd/conf/detector/*.yaml`` (package data)."""
    return ["pkg://loop_ssd.conf"]
