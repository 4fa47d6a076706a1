"""torchvision Faster R-CNN (ResNet50-FPN, MobileNetV3-Large-FPN) behind LOOP's detection contract.

torchvision reserves label 0 for the background: the model is built with ``num_classes + 1``
classes and labels are shifted by one inside, so LOOP sees ``0..num_classes-1``. torchvision's
transform scales each image so its short side is ``min_size`` (long side at most ``max_size``);
the defaults here keep a 640x480 frame at its own size instead of torchvision's 800 px upscale.
Boxes come back in the input's pixels.
"""

from __future__ import annotations

from typing import Iterator

import torch
from torch import nn

from loop_core.kit.torchvision import from_torchvision_outputs, to_torchvision_targets

VARIANTS = ("fasterrcnn_resnet50_fpn", "fasterrcnn_mobilenet_v3_large_fpn",
            "fasterrcnn_mobilenet_v3_large_320_fpn")


class FasterRCNNDetector(nn.Module):
    """One torchvision Faster R-CNN for ``num_classes`` classes (labels ``0..num_classes-1``).

    :param variant: one of :data:`VARIANTS`.
    :param min_size, max_size: torchvision's resize (short side to ``min_size``, long side capped).
    :param pretrained: torchvision's ImageNet *backbone* weights (``weights_backbone=DEFAULT``,
        downloads); the COCO detection weights (91 classes) are not used.
    :param trainable_backbone_layers: with ``pretrained``, how many backbone stages train
        (torchvision's option; without ImageNet weights every stage trains).
    :param score_threshold, nms_iou, max_detections: post-processing (per class, torchvision's).
    :param box_batch_size_per_image: RoIs sampled per image for the box head's training loss
        (torchvision's 512 dominates a CPU step; fewer is faster).
    """

    def __init__(self, num_classes: int, variant: str = "fasterrcnn_resnet50_fpn",
                 min_size: int = 480, max_size: int = 640, pretrained: bool = False,
                 trainable_backbone_layers=None, score_threshold: float = 0.01,
                 nms_iou: float = 0.5, max_detections: int = 100,
                 box_batch_size_per_image: int = 512):
        super().__init__()
        from torchvision.models import detection

        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        if variant not in VARIANTS:
            raise ValueError(f"detector.variant={variant!r}: choose one of {', '.join(VARIANTS)}")
        if not 0 < min_size <= max_size:
            raise ValueError(f"detector.min_size={min_size}, max_size={max_size}: need "
                             "0 < min_size <= max_size")
        self.model = getattr(detection, variant)(
            weights=None, weights_backbone="DEFAULT" if pretrained else None,
            num_classes=num_classes + 1,
            trainable_backbone_layers=trainable_backbone_layers if pretrained else None,
            min_size=int(min_size), max_size=int(max_size), box_score_thresh=float(score_threshold),
            box_nms_thresh=float(nms_iou), box_detections_per_img=int(max_detections),
            box_batch_size_per_image=int(box_batch_size_per_image))
        self.num_classes, self.variant = int(num_classes), variant
        #: whether the backbone starts from ImageNet weights (set by the factory): freezing a
        #: randomly initialised backbone for the first epochs only wastes them
        self.backbone_is_pretrained = bool(pretrained)

    @property
    def feature_extractor(self) -> nn.Module:
        """The ImageNet-initialisable body of the backbone (ResNet50 or MobileNetV3 features)."""
        return self.model.backbone.body

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters of the backbone body (not the FPN, the RPN or the box head)."""
        return self.model.backbone.body.parameters()

    def forward(self, images: list[torch.Tensor], targets: list[dict] | None = None):
        """Train: ``{"loss_classifier", "loss_box_reg", "loss_objectness", "loss_rpn_box_reg"}``;
        eval: per image ``boxes`` (N, 4) xyxy input pixels, ``labels`` (N,) int64 in
        ``0..num_classes-1``, ``scores`` (N,)."""
        if self.training:
            if targets is None:
                raise ValueError("in training mode the model needs targets")
            return self.model(list(images), to_torchvision_targets(targets, self.num_classes))
        return from_torchvision_outputs(self.model(list(images)))
