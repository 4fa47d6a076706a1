"""``YOLOv3Detector``: the network, letterboxing, the loss and the post-processing in one module
that follows torchvision's detection contract (see ``loop_core.hookspecs``).

Input: a list of float images ``(3, H_i, W_i)`` RGB in ``[0, 1]``, any sizes. Each is scaled so
its long side is ``input_size`` (keeping the aspect; bilinear), normalised with ImageNet's mean and std,
and padded bottom/right (grey) to a batch size that is a multiple of 32. Boxes go in and come out
in each input image's own pixels.
"""

from __future__ import annotations

import math
from typing import Iterator

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from loop_core.kit.notes import gpu_detector_note
from loop_yolov3.anchors import kmeans_anchors
from loop_yolov3.loss import yolo_loss
from loop_yolov3.model import YoloHead, build_backbone
from loop_yolov3.postprocess import flatten_predictions, select_detections

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
PAD = 32  # the deepest stride: padded sizes are multiples of it


class YOLOv3Detector(nn.Module):
    """YOLOv3 for ``num_classes`` classes (labels ``0..num_classes-1``, no background).

    :param num_classes: number of (LOOP expanded) classes.
    :param variant: ``full`` (Darknet-53 + YOLOv3's 5-conv fusion blocks) or ``tiny``.
    :param backbone: ``darknet`` (the variant's) or ``mobilenet_v2`` (torchvision's features).
    :param width_multiple: channels of the Darknet backbones and of the head.
    :param depth_multiple: residual units of Darknet-53 (extra convs of the tiny backbone).
    :param strides: prediction strides, a subset of (8, 16, 32).
    :param anchors_per_scale: anchors ``A`` per stride.
    :param anchors: ``(len(strides) * A, 2)`` sizes in network-input pixels, or ``None``: fitted
        by :meth:`prepare` (k-means on the training boxes) before training.
    :param input_size: long side of the network input, in pixels.
    :param pretrained: torchvision's ImageNet weights for ``mobilenet_v2`` (downloads; not offline).
    :param score_threshold, nms_iou, max_detections, multi_label: post-processing (eval mode).
    :param ignore_iou, box_loss, loss_weights: the loss (see :func:`loop_yolov3.loss.yolo_loss`).
    :param class_head: ``per_anchor`` (YOLOv3) or ``shared`` (one class vector per cell).
    :param class_groups: shared group logits added to the class logits (see
        :class:`loop_yolov3.model.YoloHead`); the core fills in LOOP's (base class, bin)
        groupings for the option value ``loop`` (``loop_core.model_io.resolve_class_groups``).
    """

    def __init__(self, num_classes: int, variant: str = "full", backbone: str = "darknet",
                 width_multiple: float = 1.0, depth_multiple: float = 1.0,
                 strides=(8, 16, 32), anchors_per_scale: int = 3, anchors=None,
                 input_size: int = 416, pretrained: bool = False, score_threshold: float = 0.01,
                 nms_iou: float = 0.45, max_detections: int = 100, multi_label: bool = False,
                 ignore_iou: float = 0.5, box_loss: str = "giou", loss_weights=None,
                 kmeans_seed: int = 0, class_head: str = "per_anchor", class_groups=None):
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        if input_size < PAD or input_size % PAD:
            raise ValueError(f"detector.input_size={input_size}: must be a multiple of {PAD}")
        self.num_classes, self.input_size = int(num_classes), int(input_size)
        self.variant, self.width_multiple = str(variant), float(width_multiple)
        self.backbone_name = str(backbone)
        self.backbone = build_backbone(backbone, variant, width_multiple, depth_multiple, pretrained)
        self.head = YoloHead(self.backbone.out_channels, strides, anchors_per_scale, num_classes,
                             width_multiple, convs=5 if variant == "full" else 1,
                             class_head=class_head, class_groups=class_groups)
        self.strides = self.head.strides
        self.num_anchors = len(self.strides) * int(anchors_per_scale)
        self.score_threshold, self.nms_iou = float(score_threshold), float(nms_iou)
        self.max_detections, self.multi_label = int(max_detections), bool(multi_label)
        self.ignore_iou, self.box_loss = float(ignore_iou), str(box_loss)
        self.loss_weights = dict(loss_weights or {})
        self.kmeans_seed = int(kmeans_seed)
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)
        # anchors are state: saved in checkpoints with the weights they were trained with
        self.register_buffer("anchors", torch.zeros(self.num_anchors, 2))
        self.register_buffer("anchors_ready", torch.tensor(False))
        self._pending_wh = None  # boxes given to prepare() without their image size
        #: whether the backbone starts from ImageNet weights (set by the factory): freezing a
        #: randomly initialised backbone for the first epochs only wastes them
        self.backbone_is_pretrained = bool(pretrained)
        if anchors is not None:
            self.set_anchors(np.asarray(anchors, dtype=np.float64))

    # ------------------------------------------------------------------ anchors
    def set_anchors(self, anchors_wh: np.ndarray) -> None:
        """Use ``anchors_wh`` (``(len(strides) * A, 2)``, network-input pixels), sorted by area:
        the smallest ``A`` go to the finest stride."""
        a = np.asarray(anchors_wh, dtype=np.float64)
        if a.shape != (self.num_anchors, 2) or not np.all(a > 0):
            raise ValueError(f"anchors must be {self.num_anchors} positive (w, h) pairs "
                             f"(anchors_per_scale x {len(self.strides)} strides), got shape "
                             f"{a.shape}")
        a = a[np.argsort(a.prod(1), kind="stable")]
        self.anchors.copy_(torch.as_tensor(a, dtype=torch.float32))
        self.anchors_ready.fill_(True)

    def prepare(self, train_boxes_wh: np.ndarray, image_hw=None) -> np.ndarray | None:
        """Fit the anchors by k-means (IoU distance) on the training boxes; call once before training.

        :param train_boxes_wh: ``(N, 2)`` widths and heights of the training AABBs, in the pixels
            of their images.
        :param image_hw: ``(H, W)`` of the training images, or ``(N, 2)`` one per box: the boxes are
            scaled as :meth:`forward` scales their images (long side to ``input_size``). When
            ``None``, the fit waits for the first batch and takes its first image's size (one
            camera: every frame has the same size).
        :return: the ``(K, 2)`` anchors in network-input pixels, or ``None`` while the fit waits.
            Anchors given in the config, or loaded from a checkpoint, are kept (nothing is fitted).
        """
        if bool(self.anchors_ready):
            return self.anchors.cpu().numpy().astype(np.float64)
        wh = np.asarray(train_boxes_wh, dtype=np.float64).reshape(-1, 2)
        wh_ok = (wh > 0).all(1)
        if image_hw is None:
            self._pending_wh = wh[wh_ok]
            return None
        hw = np.asarray(image_hw, dtype=np.float64)
        if hw.shape not in ((2,), (len(wh), 2)):
            raise ValueError(f"image_hw must be (H, W) or one (H, W) per box, got shape {hw.shape}")
        scale = self.input_size / hw.reshape(-1, 2).max(1)
        scaled = (wh * scale[:, None])[wh_ok]
        anchors = kmeans_anchors(scaled, self.num_anchors, seed=self.kmeans_seed)
        self.set_anchors(anchors)
        self._pending_wh = None
        return anchors

    def _ensure_anchors(self, images) -> None:
        if bool(self.anchors_ready):
            return
        pending = getattr(self, "_pending_wh", None)
        if pending is None:
            raise RuntimeError(
                "YOLOv3 has no anchors yet: call model.prepare(train_boxes_wh, image_hw) once with "
                "the training boxes (k-means), or set detector.anchors in the config")
        self.prepare(pending, tuple(images[0].shape[-2:]))

    def training_note(self, device_type: str) -> str | None:
        """On a CPU: the full Darknet-53 YOLOv3 (``width_multiple`` >= 0.75) is a GPU detector
        (BENCHMARKS.md, ``python -m bench detectors``: 0.81-0.98 training images/s on a 2-core CPU,
        against yolov3_tiny's 10)."""
        if (device_type != "cpu" or self.variant != "full" or self.backbone_name != "darknet"
                or self.width_multiple < 0.75):
            return None
        return gpu_detector_note("the full YOLOv3 (Darknet-53)", "about 0.8 images/s",
                                 "detector=yolov3_tiny (the CPU detector)")

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        """The backbone's parameters (frozen during the first epochs of the paper's schedule)."""
        return self.backbone.parameters()

    # ------------------------------------------------------------------ forward
    #: Its ONNX graph gives the right boxes at any input size (``loop_core.export``: the
    #: letterbox is traced with the input's shape, :meth:`_traced_letterbox`).
    onnx_any_size = True

    def letterbox(self, images: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 3, Hp, Wp)`` normalised batch and ``(B,)`` scales (network px per input px)."""
        if not isinstance(images, (list, tuple)) or not images:
            raise ValueError("images must be a non-empty list of (3, H, W) float tensors")
        if torch.jit.is_tracing() and len(images) == 1:
            return self._traced_letterbox(images[0])
        resized, scales = [], []
        for img in images:
            if img.ndim != 3 or img.shape[0] != 3 or not img.is_floating_point():
                raise ValueError(f"each image must be a (3, H, W) float tensor in [0, 1], got "
                                 f"{tuple(img.shape)} {img.dtype}")
            h, w = int(img.shape[-2]), int(img.shape[-1])
            s = self.input_size / max(h, w)
            size = (max(1, round(h * s)), max(1, round(w * s)))
            # plain bilinear (no antialias: ONNX opset 17 has none; at the demo's exact 1/2 it
            # averages 2x2 pixels anyway)
            resized.append(F.interpolate(img[None], size=size, mode="bilinear",
                                         align_corners=False)[0])
            scales.append(s)
        hp = math.ceil(max(r.shape[1] for r in resized) / PAD) * PAD
        wp = math.ceil(max(r.shape[2] for r in resized) / PAD) * PAD
        batch = resized[0].new_full((len(resized), 3, hp, wp), 0.5)
        for i, r in enumerate(resized):
            batch[i, :, :r.shape[1], :r.shape[2]] = r
        return (batch - self.mean) / self.std, torch.tensor(scales, device=batch.device)

    def _traced_letterbox(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`letterbox` of one image in tensor operations on its shape, so that an ONNX
        trace keeps the size dynamic (Python arithmetic on ``int(shape)`` is traced as
        constants: such a graph resized every input to the traced size)."""
        hw = torch._shape_as_tensor(img)[1:].to(torch.float32)
        s = self.input_size / hw.max()
        size = torch.clamp(torch.round(hw * s), min=1.0)
        pads = (torch.ceil(size / PAD) * PAD - size).to(torch.int64)
        resized = F.interpolate(img[None], size=(size[0].to(torch.int64), size[1].to(torch.int64)),
                                mode="bilinear", align_corners=False)
        zero = torch.zeros((), dtype=torch.int64)
        batch = F.pad(resized, [zero, pads[1], zero, pads[0]], value=0.5)
        return (batch - self.mean) / self.std, s.reshape(1)

    def raw(self, images: list[torch.Tensor]):
        """``({stride: (box_obj, cls)}, scales (B,))``: the raw maps (see ``loop_yolov3.model``)."""
        batch, scales = self.letterbox(images)
        return self.head(self.backbone(batch)), scales

    def forward(self, images: list[torch.Tensor], targets: list[dict] | None = None):
        """Train mode: ``{"loss_box", "loss_obj", "loss_cls"}``; eval mode: per image
        ``{"boxes": (N, 4) xyxy input pixels, "labels": (N,) int64, "scores": (N,)}``."""
        self._ensure_anchors(images)
        preds, scales = self.raw(images)
        if self.training:
            if targets is None:
                raise ValueError("in training mode the model needs targets")
            scaled = []
            for t, s in zip(targets, scales):
                labels = t["labels"].to(torch.long)
                if len(labels) and (labels.min() < 0 or labels.max() >= self.num_classes):
                    raise ValueError(f"target labels must be in 0..{self.num_classes - 1}, got "
                                     f"{labels.min().item()}..{labels.max().item()}")
                scaled.append({"boxes": t["boxes"].to(torch.float32).reshape(-1, 4) * s,
                               "labels": labels})
            return yolo_loss(preds, scaled, self.anchors, self.num_classes, self.ignore_iou,
                             self.box_loss, self.loss_weights)
        boxes, obj, cls = flatten_predictions(preds, self.anchors)
        out = []
        for i, img in enumerate(images):
            det = select_detections(boxes[i], obj[i], cls[i], self.score_threshold, self.nms_iou,
                                    self.max_detections, self.multi_label)
            h, w = img.shape[-2:]
            b = det["boxes"] / scales[i]
            b[:, 0::2] = b[:, 0::2].clamp(0, w)
            b[:, 1::2] = b[:, 1::2].clamp(0, h)
            out.append({"boxes": b, "labels": det["labels"], "scores": det["scores"]})
        return out
