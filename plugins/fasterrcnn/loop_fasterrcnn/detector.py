"""torchvision Faster R-CNN (ResNet50-FPN, MobileNetV3-Large-FPN) behind LOOP's detection contract.

torchvision reserves label 0 for the background: the model is built with ``num_classes + 1``
classes and labels are shifted by one inside, so LOOP sees ``0..num_classes-1``. torchvision's
transform scales each image so its short side is ``min_size`` (long side at most ``max_size``);
the defaults here keep a 640x480 frame at its own size instead of torchvision's 800 px upscale.
Boxes come back in the input's pixels.

The RPN's anchor sizes are state, saved with the weights. With ``anchor_sizes: auto``
:meth:`FasterRCNNDetector.prepare` fits them to the training parts before training
(:func:`fit_anchor_sizes`), as YOLOv3 fits its anchors by k-means: torchvision's 32-512 px
are laid out for COCO, whose objects fill the frame far more than parts on a table.

With ``class_groups`` (``loop``: the core's (part, bin) groupings, ``loop_core.hookspecs``) the box
predictor adds one logit per group to each class's own (:class:`GroupedBoxPredictor`), as
``loop_yolov3``'s and ``loop_ssd``'s heads do: a part's identity is learnt from all its bins.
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

VARIANTS = ("fasterrcnn_resnet50_fpn", "fasterrcnn_mobilenet_v3_large_fpn",
            "fasterrcnn_mobilenet_v3_large_320_fpn")


def fit_anchor_sizes(sizes_px: np.ndarray, levels: int, per_level: int, shared: bool,
                     low_pct: float = 2.0, high_pct: float = 98.0) -> list[list[float]]:
    """``levels`` rows of ``per_level`` anchor sizes (network-input pixels) fitted to parts.

    :param sizes_px: ``(N,)`` each training box's ``sqrt(w * h)`` in network-input pixels.
    :param shared: every feature map has the same sizes (torchvision's MobileNetV3 FPN): the
        ``per_level`` sizes are the sizes' quantiles at evenly spaced percentiles from
        ``low_pct`` to ``high_pct``, repeated on each map. Otherwise (ResNet50 FPN: one size a
        map, finest first) the ``levels * per_level`` quantiles are dealt out in order.
    """
    r = np.asarray(sizes_px, dtype=np.float64).ravel()
    r = r[np.isfinite(r) & (r > 0)]
    if not len(r):
        raise ValueError("no training boxes to fit the anchors to: give boxes, or set "
                         "detector.anchor_sizes=null (torchvision's)")
    count = per_level if shared else levels * per_level
    q = np.percentile(r, np.linspace(low_pct, high_pct, count))
    q = np.maximum.accumulate(np.maximum(np.round(q, 1), 1.0))
    rows = [q.tolist()] * levels if shared else q.reshape(levels, per_level).tolist()
    return [[float(v) for v in row] for row in rows]


class GroupedBoxPredictor(nn.Module):
    """torchvision's ``FastRCNNPredictor`` with group logits added to the classes' own.

    ``forward(x) -> (scores (R, 1 + C), deltas (R, 4 (1 + C)))`` for ``R`` RoI features: column 0
    of ``scores`` is the background's logit, column ``1 + k`` is ``own[k] + sum_f
    group[index[f, k]]``, ``group`` a linear layer with one column per group; the box deltas are
    the predictor's own.
    """

    def __init__(self, own: nn.Module, num_groups: int, index: torch.Tensor):
        super().__init__()
        self.own = own
        self.groups = nn.Linear(own.cls_score.in_features, int(num_groups))
        self.register_buffer("index", index, persistent=False)

    @property
    def cls_score(self) -> nn.Module:  # what torchvision's code and ours read of a predictor
        return self.own.cls_score

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        scores, deltas = self.own(x)
        g = self.groups(x.flatten(start_dim=1))
        return torch.cat([scores[:, :1], add_group_logits(scores[:, 1:], g, self.index)],
                         dim=1), deltas


class FasterRCNNDetector(FitsGeneratorSizes, nn.Module):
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
    :param anchor_sizes: the RPN's anchor sizes: ``None`` (torchvision's), ``"auto"`` (fitted to
        the training boxes by :meth:`prepare`; torchvision's until then) or one row of sizes per
        feature map (network-input pixels, as many per row as torchvision's variant has).
    :param representation_size: width of the box head's two fully connected layers
        (torchvision's 1024: on a CPU they dominate each RoI's cost).
    :param rpn_options: torchvision's RPN options (``rpn_pre_nms_top_n_train``,
        ``rpn_post_nms_top_n_train``, ``rpn_pre_nms_top_n_test``, ``rpn_post_nms_top_n_test``,
        ``rpn_batch_size_per_image``, ``rpn_score_thresh``); ``None`` entries keep its default.
    :param class_groups: ``None`` or a list of groupings, each a list of ``num_classes`` group
        ids (:class:`GroupedBoxPredictor`; the option value ``loop`` is resolved by the core
        before it reaches here).
    """

    def __init__(self, num_classes: int, variant: str = "fasterrcnn_resnet50_fpn",
                 min_size: int = 480, max_size: int = 640, pretrained: bool = False,
                 trainable_backbone_layers=None, score_threshold: float = 0.01,
                 nms_iou: float = 0.5, max_detections: int = 100,
                 box_batch_size_per_image: int = 512, anchor_sizes=None,
                 representation_size: int = 1024, rpn_options=None, class_groups=None):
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
            box_batch_size_per_image=int(box_batch_size_per_image),
            **{k: v for k, v in (rpn_options or {}).items() if v is not None})
        heads = self.model.roi_heads
        if int(representation_size) != heads.box_predictor.cls_score.in_features:
            from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead

            if int(representation_size) < 1:
                raise ValueError(f"detector.representation_size={representation_size}: need >= 1")
            size = heads.box_roi_pool.output_size
            size = size[0] * size[1] if isinstance(size, (tuple, list)) else size * size
            heads.box_head = TwoMLPHead(self.model.backbone.out_channels * size,
                                        int(representation_size))
            heads.box_predictor = FastRCNNPredictor(int(representation_size), num_classes + 1)
        index = group_index(class_groups, num_classes)
        if len(index):
            heads.box_predictor = GroupedBoxPredictor(heads.box_predictor, int(index.max()) + 1,
                                                      index)
        self.num_classes, self.variant = int(num_classes), variant
        self.min_size, self.max_size = int(min_size), int(max_size)
        self.representation_size = int(representation_size)
        #: whether the backbone starts from ImageNet weights (set by the factory): freezing a
        #: randomly initialised backbone for the first epochs only wastes them
        self.backbone_is_pretrained = bool(pretrained)
        # the anchor sizes are state: saved in checkpoints with the weights they were trained
        # with, and put into the RPN's generator whenever a state dict is loaded
        generator = self.model.rpn.anchor_generator
        self.generator_state, self.fits_generator = "anchor_sizes", anchor_sizes == "auto"
        self.shared_sizes = len(set(generator.sizes)) == 1
        register_generator_state(self, "anchor_sizes", generator.sizes, "_use_anchor_sizes")
        if anchor_sizes not in (None, "auto"):
            self.set_anchor_sizes(anchor_sizes)

    # ------------------------------------------------------------------ anchors
    def set_anchor_sizes(self, sizes) -> None:
        """Use ``sizes``: one row per feature map, each as long as the variant's, in pixels."""
        shape = tuple(self.anchor_sizes.shape)
        try:
            values = torch.tensor(sizes, dtype=torch.float64)
        except (TypeError, ValueError):
            values = None
        if values is None or tuple(values.shape) != shape or not bool((values > 0).all()):
            raise ValueError(f"detector.anchor_sizes={sizes!r}: give {shape[0]} rows of "
                             f"{shape[1]} positive sizes (network-input pixels, one row per "
                             f"feature map), 'auto', or null")
        self.anchor_sizes.copy_(values)
        self._use_anchor_sizes()

    def _use_anchor_sizes(self) -> None:
        from torchvision.models.detection.anchor_utils import AnchorGenerator

        old = self.model.rpn.anchor_generator
        sizes = tuple(tuple(float(v) for v in row) for row in self.anchor_sizes.tolist())
        if sizes != tuple(tuple(float(v) for v in row) for row in old.sizes):
            self.model.rpn.anchor_generator = AnchorGenerator(sizes, old.aspect_ratios)

    def fit_generator(self, wh: np.ndarray, image_hw: tuple[float, float]) -> None:
        """``anchor_sizes: auto``: the RPN's anchors fitted to the training boxes ``wh``
        (:func:`fit_anchor_sizes`, in the network's pixels: scaled as torchvision's transform
        scales images ``image_hw``)."""
        h, w = image_hw
        scale = min(self.min_size / min(h, w), self.max_size / max(h, w))
        levels, per_level = self.anchor_sizes.shape
        self.set_anchor_sizes(fit_anchor_sizes(np.sqrt(wh.prod(1)) * scale, levels, per_level,
                                               self.shared_sizes))

    def generator_sizes(self) -> list[list[float]]:
        return self.anchor_sizes.tolist()

    def training_note(self, device_type: str) -> str | None:
        """On a CPU: the ResNet50 FPN, and the MobileNetV3 FPN above 320 px with torchvision's
        1024-wide box head, are GPU detectors (``python -m bench detectors``: 0.24 and 0.84
        training images/s on a 2-core CPU at 480 px, against yolov3_tiny's 10-12; the second in
        bench/results/superseded-benchmarks.md; the preset's light heads at 480 px: 2.5-2.7)."""
        if device_type != "cpu":
            return None
        if self.variant == "fasterrcnn_resnet50_fpn":
            speed = "about 0.2 images/s"
        elif self.min_size > 320 and self.representation_size >= 1024:
            speed = (f"about 0.8 images/s at min_size={self.min_size} with torchvision's "
                     f"1024-wide box head")
        else:
            return None
        return gpu_detector_note(self.variant, speed,
                                 "detector=fasterrcnn_mobilenet (its CPU preset: light heads) or "
                                 "yolov3_tiny (the CPU detector)")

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
            self.prepare_on_first_batch(images)
            return self.model(list(images), to_torchvision_targets(targets, self.num_classes))
        return from_torchvision_outputs(self.model(list(images)))
