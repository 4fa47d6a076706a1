"""torchvision SSD300-VGG16 and SSDlite320-MobileNetV3-Large behind LOOP's detection contract.

torchvision reserves label 0 for the background: the model is built with ``num_classes + 1``
classes, targets are shifted up by one on the way in and detections down by one on the way out,
so LOOP sees labels ``0..num_classes-1``. torchvision's own transform resizes every image to the
model's fixed square size (300 or 320) and maps the boxes back to the input's pixels.
"""

from __future__ import annotations

from typing import Iterator

import torch
from torch import nn

from loop_core.kit.torchvision import from_torchvision_outputs, to_torchvision_targets

VARIANTS = ("ssd300_vgg16", "ssdlite320_mobilenet_v3_large")
NATIVE_SIZE = {"ssd300_vgg16": 300, "ssdlite320_mobilenet_v3_large": 320}


class SSDDetector(nn.Module):
    """One torchvision SSD model for ``num_classes`` classes (labels ``0..num_classes-1``).

    :param variant: one of :data:`VARIANTS`.
    :param input_size: side of the square network input; ``None`` = the variant's native size.
        SSD300's default boxes are laid out for 300 px only; SSDlite adapts to any size.
    :param pretrained: torchvision's ImageNet *backbone* weights (``weights_backbone=DEFAULT``,
        downloads). The COCO detection weights are not used: their 91 classes are not LOOP's.
    :param score_threshold, nms_iou, max_detections, topk_candidates: post-processing.
    """

    def __init__(self, num_classes: int, variant: str = "ssd300_vgg16", input_size=None,
                 pretrained: bool = False, score_threshold: float = 0.01, nms_iou: float = 0.45,
                 max_detections: int = 100, topk_candidates: int = 400):
        super().__init__()
        from torchvision.models.detection import ssd300_vgg16, ssdlite320_mobilenet_v3_large

        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        if variant not in VARIANTS:
            raise ValueError(f"detector.variant={variant!r}: choose one of {', '.join(VARIANTS)}")
        size = NATIVE_SIZE[variant] if input_size is None else int(input_size)
        if variant == "ssd300_vgg16" and size != 300:
            raise ValueError(f"detector.input_size={size}: ssd300_vgg16's default boxes are laid "
                             "out for 300 px; set input_size=null (or use "
                             "variant=ssdlite320_mobilenet_v3_large, which takes any size)")
        builder = ssd300_vgg16 if variant == "ssd300_vgg16" else ssdlite320_mobilenet_v3_large
        self.model = builder(weights=None, weights_backbone="DEFAULT" if pretrained else None,
                             num_classes=num_classes + 1)
        self.model.transform.min_size = (size,)
        self.model.transform.max_size = size
        self.model.transform.fixed_size = (size, size)
        self.model.score_thresh = float(score_threshold)
        self.model.nms_thresh = float(nms_iou)
        self.model.detections_per_img = int(max_detections)
        self.model.topk_candidates = int(topk_candidates)
        self.num_classes, self.variant, self.input_size = int(num_classes), variant, size
        #: whether the backbone starts from ImageNet weights (set by the factory): freezing a
        #: randomly initialised backbone for the first epochs only wastes them
        self.backbone_is_pretrained = bool(pretrained)

    @property
    def feature_extractor(self) -> nn.Module:
        """The ImageNet-initialisable part of the backbone (VGG16 or MobileNetV3 ``features``)."""
        return self.model.backbone.features

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters of the classifier backbone (not SSD's extra layers, not the heads)."""
        if self.variant == "ssd300_vgg16":  # VGG's conv5 lives in the first extra block
            yield from self.model.backbone.features.parameters()
            yield from self.model.backbone.extra[0].parameters()
        else:
            yield from self.model.backbone.features.parameters()

    def forward(self, images: list[torch.Tensor], targets: list[dict] | None = None):
        """Train: ``{"bbox_regression", "classification"}``; eval: per image ``boxes``
        (N, 4) xyxy input pixels, ``labels`` (N,) int64 in ``0..num_classes-1``, ``scores`` (N,)."""
        if self.training:
            if targets is None:
                raise ValueError("in training mode the model needs targets")
            targets = to_torchvision_targets(targets, self.num_classes)
            if len(images) < 2 and self.variant.startswith("ssdlite"):
                # one image (an epoch's last batch): the 1x1 maps of SSDlite's extra layers hold
                # one value per channel, too few for batch statistics; its BatchNorm layers
                # normalise it with their running statistics instead (and keep them as they are)
                with _batchnorm_frozen(self.model):
                    return self.model(list(images), targets)
            return self.model(list(images), targets)
        return from_torchvision_outputs(self.model(list(images)))


class _batchnorm_frozen:
    """Within: every BatchNorm layer of ``module`` in evaluation mode (running statistics, not
    updated); on exit each layer's mode is restored."""

    def __init__(self, module: nn.Module):
        self.layers = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]

    def __enter__(self):
        self.modes = [m.training for m in self.layers]
        for m in self.layers:
            m.eval()

    def __exit__(self, *exc):
        for m, mode in zip(self.layers, self.modes):
            m.train(mode)
