"""torchvision SSD300-VGG16 and SSDlite320-MobileNetV3-Large behind LOOP's detection contract.

torchvision reserves label 0 for the background: the model is built with ``num_classes + 1``
classes, targets are shifted up by one on the way in and detections down by one on the way out,
so LOOP sees labels ``0..num_classes-1``. torchvision's own transform resizes every image to the
model's fixed square size (300 or 320) and maps the boxes back to the input's pixels.

The default boxes' scales (torchvision's ``DefaultBoxGenerator``: one scale per feature map, plus
one past the last, as fractions of the input's side) are state, saved with the weights. With
``box_scales: auto`` :meth:`SSDDetector.prepare` fits them to the training parts before training
(:func:`fit_box_scales`), as YOLOv3 fits its anchors by k-means: torchvision's scales start at a
fifth of the image, larger than most parts a camera over a table sees.

With ``class_groups`` (``loop``: the core's (part, bin) groupings, ``loop_core.hookspecs``) the
classification head adds one logit per group to each class's own, as ``loop_yolov3``'s head does
(:class:`GroupedClassificationHead`): a part's identity is learnt from all its bins.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np
import torch
from torch import nn

from loop_core.kit.class_groups import add_group_logits, group_index
from loop_core.kit.notes import gpu_detector_note
from loop_core.kit.torchvision import (FitsGeneratorSizes, from_torchvision_outputs,
                                       register_generator_state, to_torchvision_targets)

VARIANTS = ("ssd300_vgg16", "ssdlite320_mobilenet_v3_large")
NATIVE_SIZE = {"ssd300_vgg16": 300, "ssdlite320_mobilenet_v3_large": 320}
#: feature maps whose default boxes the parts' sizes are spread over (the finest; the coarser
#: maps continue the same ratio): strides 16-64 px of SSDlite's 320 px input
PART_LEVELS = 3


def fit_box_scales(rel_sizes: np.ndarray, levels: int, low_pct: float = 20.0,
                   high_pct: float = 95.0) -> list[float]:
    """``levels + 1`` default-box scales (fractions of the input's side) fitted to parts.

    :param rel_sizes: ``(N,)`` each training box's size relative to its image,
        ``sqrt(w * h / (W * H))`` (a fixed-size resize keeps it).
    :return: a geometric series from the ``low_pct`` percentile of the sizes, reaching the
        ``high_pct`` percentile at the :data:`PART_LEVELS`-th map and going on at the same ratio,
        each scale at most 1; the last (torchvision's extra scale past the last map) is 1.
    """
    r = np.asarray(rel_sizes, dtype=np.float64).ravel()
    r = r[np.isfinite(r) & (r > 0)]
    if not len(r):
        raise ValueError("no training boxes to fit the default boxes to: give boxes, or set "
                         "detector.box_scales=null (torchvision's)")
    low, high = np.percentile(r, [low_pct, high_pct])
    low = float(min(max(low, 1e-3), 1.0))
    ratio = max(float(high) / low, 1.0 + 1e-6) ** (1.0 / max(min(PART_LEVELS, levels) - 1, 1))
    ratio = max(ratio, 1.05)  # parts of one size: still distinct maps
    return [min(low * ratio ** k, 1.0) for k in range(levels)] + [1.0]


class GroupedClassificationHead(nn.Module):
    """torchvision's SSD classification head with group logits added to the classes' own.

    ``forward(features) -> (N, HWA, 1 + C)``: column 0 is the background's logit, column
    ``1 + k`` is ``own[k] + sum_f group[index[f, k]]``, where ``group`` comes from a second head
    of the same kind with one column per group.
    """

    def __init__(self, own: nn.Module, groups: nn.Module, index: torch.Tensor):
        super().__init__()
        self.own, self.groups = own, groups
        self.register_buffer("index", index, persistent=False)

    def forward(self, x: list[torch.Tensor]) -> torch.Tensor:
        logits = self.own(x)
        g = self.groups(x)
        return torch.cat([logits[..., :1], add_group_logits(logits[..., 1:], g, self.index)],
                         dim=-1)


def _group_head(model, variant: str, num_groups: int) -> nn.Module:
    """A classification head of ``model``'s kind with ``num_groups`` columns."""
    from functools import partial

    from torchvision.models.detection.ssd import SSDClassificationHead
    from torchvision.models.detection.ssdlite import SSDLiteClassificationHead

    head = model.head.classification_head
    anchors = model.anchor_generator.num_anchors_per_location()
    if variant.startswith("ssdlite"):
        channels = [block[0][0].in_channels for block in head.module_list]
        return SSDLiteClassificationHead(channels, anchors, num_groups,
                                         partial(nn.BatchNorm2d, eps=0.001, momentum=0.03))
    return SSDClassificationHead([conv.in_channels for conv in head.module_list], anchors,
                                 num_groups)


class SSDDetector(FitsGeneratorSizes, nn.Module):
    """One torchvision SSD model for ``num_classes`` classes (labels ``0..num_classes-1``).

    :param variant: one of :data:`VARIANTS`.
    :param input_size: side of the square network input; ``None`` = the variant's native size.
        SSD300's default boxes are laid out for 300 px only; SSDlite adapts to any size.
    :param pretrained: torchvision's ImageNet *backbone* weights (``weights_backbone=DEFAULT``,
        downloads). The COCO detection weights are not used: their 91 classes are not LOOP's.
    :param box_scales: the default boxes' scales: ``None`` (torchvision's), ``"auto"``
        (fitted to the training boxes by :meth:`prepare`; torchvision's until then) or a list of
        one scale per feature map plus one (fractions of the input's side, increasing).
    :param class_groups: ``None`` or a list of groupings, each a list of ``num_classes`` group
        ids (:class:`GroupedClassificationHead`; the option value ``loop`` is resolved by the
        core before it reaches here).
    :param score_threshold, nms_iou, max_detections, topk_candidates: post-processing.
    """

    def __init__(self, num_classes: int, variant: str = "ssd300_vgg16", input_size=None,
                 pretrained: bool = False, box_scales=None, class_groups=None,
                 score_threshold: float = 0.01,
                 nms_iou: float = 0.45, max_detections: int = 100, topk_candidates: int = 400):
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
        index = group_index(class_groups, num_classes)
        if len(index):
            self.model.head.classification_head = GroupedClassificationHead(
                self.model.head.classification_head,
                _group_head(self.model, variant, int(index.max()) + 1), index)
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
        # the default boxes' scales are state: saved in checkpoints with the weights they were
        # trained with, and put into the generator whenever a state dict is loaded
        generator = self.model.anchor_generator
        self.levels = len(generator.aspect_ratios)
        self.generator_state, self.fits_generator = "box_scales", box_scales == "auto"
        register_generator_state(self, "box_scales", generator.scales, "_use_box_scales")
        if box_scales not in (None, "auto"):
            self.set_box_scales(box_scales)

    # ------------------------------------------------------------------ default boxes
    def set_box_scales(self, scales) -> None:
        """Use ``scales`` (one per feature map plus one, increasing, in ``(0, 1.5]``)."""
        values = [float(v) for v in scales]
        if (len(values) != self.levels + 1 or not all(0 < v <= 1.5 for v in values)
                or any(b < a for a, b in zip(values, values[1:]))):
            raise ValueError(f"detector.box_scales={scales!r}: give {self.levels + 1} increasing "
                             f"scales in (0, 1.5] (fractions of the input's side: one per "
                             f"feature map and one past the last), 'auto', or null")
        self.box_scales.copy_(torch.tensor(values, dtype=torch.float64))
        self._use_box_scales()

    def _use_box_scales(self) -> None:
        from torchvision.models.detection.anchor_utils import DefaultBoxGenerator

        old = self.model.anchor_generator
        scales = [float(v) for v in self.box_scales]
        if scales != [float(v) for v in old.scales]:
            self.model.anchor_generator = DefaultBoxGenerator(
                old.aspect_ratios, scales=scales, steps=old.steps, clip=old.clip)

    def fit_generator(self, wh: np.ndarray, image_hw: tuple[float, float]) -> None:
        """``box_scales: auto``: the default boxes fitted to the training boxes ``wh`` of images
        ``image_hw`` (:func:`fit_box_scales`, as fractions of the image)."""
        h, w = image_hw
        self.set_box_scales(fit_box_scales(np.sqrt(wh.prod(1) / (h * w)), self.levels))

    def generator_sizes(self) -> list[float]:
        return [float(v) for v in self.box_scales]

    def training_note(self, device_type: str) -> str | None:
        """On a CPU: SSD300-VGG16 is a GPU detector (BENCHMARKS.md, ``python -m bench
        detectors``: 0.47-0.57 training images/s on a 2-core CPU, against yolov3_tiny's 10-12)."""
        if device_type != "cpu" or self.variant != "ssd300_vgg16":
            return None
        return gpu_detector_note("ssd300_vgg16", "about 0.5 images/s",
                                 "detector=ssdlite or yolov3_tiny (the CPU detector)")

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
            self.prepare_on_first_batch(images)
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
