"""The YOLOv3 network: backbones (Darknet-53, a tiny variant, MobileNetV2) and the multi-scale head.

Shapes: images ``(B, 3, H, W)`` with ``H, W`` multiples of 32. A backbone returns a dict
``{stride: (B, C_stride, H/stride, W/stride)}`` for the strides 8, 16 and 32; the head fuses them
top-down (deepest first: a conv set, then a 1x1 lateral conv upsampled x2 and concatenated with the
next finer map, as in YOLOv3) and predicts at each requested stride a map
``(box_obj, cls)``: ``box_obj`` ``(B, A, H/stride, W/stride, 5)`` raw ``(tx, ty, tw, th, objectness)``
and ``cls`` ``(B, A_c, H/stride, W/stride, num_classes)`` raw class logits, where ``A_c = A``
(YOLOv3: every anchor its own classes) or ``A_c = 1`` (``class_head="shared"``: one set of class
logits per cell, shared by its anchors, which makes the last conv ~3x narrower for LOOP's hundreds
of expanded classes).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from loop_core.kit.class_groups import add_group_logits, group_index

STRIDES = (8, 16, 32)


def scaled(channels: int, width: float, minimum: int = 8) -> int:
    """``channels * width`` rounded to a multiple of 8 (at least ``minimum``)."""
    return max(minimum, int(round(channels * width / 8.0)) * 8)


class ConvBNAct(nn.Sequential):
    """Conv2d (no bias) + BatchNorm + LeakyReLU(0.1): Darknet's one building block."""

    def __init__(self, c_in: int, c_out: int, k: int = 3, s: int = 1):
        super().__init__(nn.Conv2d(c_in, c_out, k, s, k // 2, bias=False),
                         nn.BatchNorm2d(c_out), nn.LeakyReLU(0.1, inplace=True))


class Residual(nn.Module):
    """Darknet's residual unit: 1x1 to half the channels, 3x3 back, plus the input."""

    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(ConvBNAct(c, c // 2, 1), ConvBNAct(c // 2, c, 3))

    def forward(self, x):
        return x + self.body(x)


class Darknet53(nn.Module):
    """Darknet-53: a 3x3 stem and five stride-2 stages of (1, 2, 8, 8, 4) residual units.

    :param width: channel multiplier (1.0 = 32..1024 channels).
    :param depth: residual-unit multiplier (each stage keeps at least one unit).
    """

    STAGES = ((64, 1), (128, 2), (256, 8), (512, 8), (1024, 4))

    def __init__(self, width: float = 1.0, depth: float = 1.0):
        super().__init__()
        c = scaled(32, width)
        self.stem = ConvBNAct(3, c, 3)
        stages = []
        for c_out, n in self.STAGES:
            c_out = scaled(c_out, width)
            units = [Residual(c_out) for _ in range(max(1, round(n * depth)))]
            stages.append(nn.Sequential(ConvBNAct(c, c_out, 3, 2), *units))
            c = c_out
        self.stages = nn.ModuleList(stages)
        self.out_channels = {8: scaled(256, width), 16: scaled(512, width), 32: scaled(1024, width)}

    def forward(self, x) -> dict[int, torch.Tensor]:
        x = self.stem(x)
        out = {}
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i >= 2:
                out[2 ** (i + 1)] = x
        return out


class TinyDarknet(nn.Module):
    """YOLOv3-tiny's backbone: 3x3 convs of 16..512 channels between 2x2 max-pools, then a 3x3
    conv widening the stride-32 map to 1024 channels.

    :param width: channel multiplier. ``depth`` adds ``round(depth) - 1`` extra 3x3 convs to each
        of the stride-8, 16 and 32 stages (depth 1.0 = the plain tiny network).
    """

    def __init__(self, width: float = 1.0, depth: float = 1.0):
        super().__init__()
        extra = max(0, round(depth) - 1)
        c = [scaled(k, width) for k in (16, 32, 64, 128, 256, 512)]

        def more(ch):
            return [ConvBNAct(ch, ch, 3) for _ in range(extra)]

        def pool():
            return nn.MaxPool2d(2, 2)

        self.stem = nn.Sequential(ConvBNAct(3, c[0]), pool(), ConvBNAct(c[0], c[1]), pool(),
                                  ConvBNAct(c[1], c[2]), pool())                     # stride 8
        self.s8 = nn.Sequential(ConvBNAct(c[2], c[3]), *more(c[3]))
        self.s16 = nn.Sequential(pool(), ConvBNAct(c[3], c[4]), *more(c[4]))
        self.s32 = nn.Sequential(pool(), ConvBNAct(c[4], c[5]), *more(c[5]),
                                 ConvBNAct(c[5], 2 * c[5]))
        self.out_channels = {8: c[3], 16: c[4], 32: 2 * c[5]}

    def forward(self, x) -> dict[int, torch.Tensor]:
        x8 = self.s8(self.stem(x))
        x16 = self.s16(x8)
        return {8: x8, 16: x16, 32: self.s32(x16)}


class MobileNetV2Backbone(nn.Module):
    """torchvision's MobileNetV2 ``features`` (``weights=None``) tapped at strides 8, 16 and 32.

    The last 1x1 conv to 1280 channels (``features[18]``) is kept in ``features`` so that an
    ImageNet state dict loads strictly, but it is not run: the stride-32 map is ``features[17]``'s
    320 channels.
    """

    TAPS = {8: 7, 16: 14, 32: 18}  # feature index after which each stride's map is taken

    def __init__(self, pretrained: bool = False):
        super().__init__()
        from torchvision.models import MobileNet_V2_Weights, mobilenet_v2

        weights = MobileNet_V2_Weights.DEFAULT if pretrained else None
        self.features = mobilenet_v2(weights=weights).features
        self.out_channels = {8: 32, 16: 96, 32: 320}

    def forward(self, x) -> dict[int, torch.Tensor]:
        out, start = {}, 0
        for stride, end in self.TAPS.items():
            for layer in self.features[start:end]:
                x = layer(x)
            out[stride], start = x, end
        return out


def build_backbone(name: str, variant: str, width: float, depth: float, pretrained: bool):
    """The backbone for ``backbone`` (``darknet`` | ``mobilenet_v2``) and ``variant`` (``full`` | ``tiny``)."""
    if name == "mobilenet_v2":
        return MobileNetV2Backbone(pretrained)
    if name != "darknet":
        raise ValueError(f"detector.backbone={name!r}: choose one of darknet, mobilenet_v2")
    if pretrained:
        raise ValueError("detector.pretrained=true: there are no published Darknet weights in "
                         "torchvision; use backbone=mobilenet_v2 (ImageNet weights) or "
                         "backbone_weights=PATH for a Darknet state dict of your own")
    if variant == "full":
        return Darknet53(width, depth)
    if variant == "tiny":
        return TinyDarknet(width, depth)
    raise ValueError(f"detector.variant={variant!r}: choose one of full, tiny")


class GroupedLogits:
    """One level's class logits kept as their parts (:class:`YoloHead` with ``class_groups``).

    ``own`` ``(B, A_c, C, H, W)`` and ``groups`` ``(B, A_c, G, H, W)`` are views of the prediction
    conv's output; class ``k``'s logit is ``own[k] + sum_f groups[group_index[f][k]]``. The whole
    map (:meth:`full`, ``(B, A_c, H, W, C)``) is what inference needs; the loss reads the logits
    of a few cells (:meth:`at`), which costs a gather over ``C`` values per cell instead of
    building, and differentiating through, ``B * A_c * H * W * C`` sums. Both give the same
    values (the same additions in the same order).
    """

    def __init__(self, own: torch.Tensor, groups: torch.Tensor, group_index: tuple):
        self.own, self.groups, self.group_index = own, groups, group_index

    @property
    def shape(self) -> tuple:
        """The shape of :meth:`full`: ``(B, A_c, H, W, C)``."""
        b, a, c, h, w = self.own.shape
        return (b, a, h, w, c)

    def float(self) -> "GroupedLogits":
        return GroupedLogits(self.own.float(), self.groups.float(), self.group_index)

    def sum(self) -> torch.Tensor:
        """The sum of the parts (not of :meth:`full`): what keeps every logit in the graph."""
        return self.own.sum() + self.groups.sum()

    def _combine(self, own: torch.Tensor, groups: torch.Tensor, dim: int) -> torch.Tensor:
        """``own + sum_f groups[group_index[f]]``, the classes along ``dim`` of both."""
        return add_group_logits(own, groups, self.group_index, dim)

    def at(self, b, a, gy, gx) -> torch.Tensor:
        """``(P, C)``: the logits of the cells ``(b[i], a[i], gy[i], gx[i])``."""
        return self._combine(self.own[b, a, :, gy, gx], self.groups[b, a, :, gy, gx], 1)

    def full(self) -> torch.Tensor:
        """``(B, A_c, H, W, C)``: every class's logit at every cell."""
        # gathered along the channels, where each logit is a contiguous (H, W) plane, then
        # permuted (several times faster than on the permuted view)
        return self._combine(self.own, self.groups, 2).permute(0, 1, 3, 4, 2)


class YoloHead(nn.Module):
    """Top-down fusion of the backbone maps and one prediction conv per requested stride.

    :param in_channels: ``{stride: channels}`` of the backbone maps (8, 16, 32).
    :param strides: strides that get a prediction (a subset of 8, 16, 32).
    :param num_anchors: anchors per stride ``A``.
    :param num_classes: classes ``C``; each anchor predicts ``5 + C`` numbers.
    :param width: channel multiplier of the neck (YOLOv3: 512, 256, 128 at strides 32, 16, 8).
    :param convs: convs per fusion block: 5 (YOLOv3's 1x1/3x3 set) or 1 (the tiny variant's 1x1).
    :param class_head: ``per_anchor`` (YOLOv3) or ``shared`` (class logits once per cell).
    :param class_groups: ``None`` or a list of groupings, each a list of ``C`` non-negative ints
        (the group of every class). Each grouping adds one logit per group, added to the logit of
        every class of the group: ``logit[k] = own[k] + sum_f group_f[class_groups[f][k]]``.
        With LOOP's (base class, bin) groupings a part's identity is learnt from all its bins and
        a heading from all parts, instead of each of the 432 expanded classes from its own few
        examples.
    """

    def __init__(self, in_channels: dict, strides, num_anchors: int, num_classes: int,
                 width: float = 1.0, convs: int = 5, class_head: str = "per_anchor",
                 class_groups=None):
        super().__init__()
        if class_head not in ("per_anchor", "shared"):
            raise ValueError(f"detector.class_head={class_head!r}: choose per_anchor or shared")
        self.num_classes = num_classes
        index = group_index(class_groups, num_classes)
        self.num_group_logits = int(index.max()) + 1 if index.numel() else 0
        self.register_buffer("group_index", index, persistent=False)
        self.class_anchors = num_anchors if class_head == "per_anchor" else 1
        self.strides = tuple(sorted(int(s) for s in strides))
        bad = [s for s in self.strides if s not in STRIDES]
        if bad or not self.strides:
            raise ValueError(f"detector.strides={list(strides)}: each must be one of {STRIDES}")
        self.levels = [s for s in reversed(STRIDES) if s >= self.strides[0]]  # deepest first
        self.num_anchors = num_anchors
        self.fuse, self.lateral, self.predict = nn.ModuleDict(), nn.ModuleDict(), nn.ModuleDict()
        lateral_c = 0
        for s in self.levels:
            c = scaled(512 * s // 32, width)
            c_in = in_channels[s] + lateral_c
            layers = [ConvBNAct(c_in, c, 1)]
            for i in range(convs - 1):
                layers.append(ConvBNAct(c, 2 * c, 3) if i % 2 == 0 else ConvBNAct(2 * c, c, 1))
            self.fuse[str(s)] = nn.Sequential(*layers)
            if s in self.strides:
                self.predict[str(s)] = nn.Sequential(
                    ConvBNAct(c, 2 * c, 3),
                    nn.Conv2d(2 * c, num_anchors * 5 + self.class_anchors
                              * (num_classes + self.num_group_logits), 1))
            if s != self.levels[-1]:
                lateral_c = c // 2
                self.lateral[str(s)] = ConvBNAct(c, lateral_c, 1)
        self.init_biases()

    def init_biases(self, prior: float = 0.01) -> None:
        """Objectness and class biases start at ``logit(prior)``: few boxes fire at first."""
        b0 = -math.log((1 - prior) / prior)
        for seq in self.predict.values():
            conv = seq[-1]
            bias = conv.bias.detach()
            nn.init.normal_(conv.weight, std=0.01)
            bias.fill_(b0)  # objectness and classes
            bias[:self.num_anchors * 5].view(self.num_anchors, 5)[:, :4] = 0.0  # box offsets
            if self.num_group_logits:  # group logits start at 0: the class prior is unchanged
                bias.view(-1)[self.num_anchors * 5:].view(
                    self.class_anchors, -1)[:, self.num_classes:] = 0.0

    def forward(self, feats: dict[int, torch.Tensor]) -> dict[int, tuple]:
        out, x = {}, None
        for s in self.levels:
            f = feats[s] if x is None else torch.cat(
                [feats[s], F.interpolate(x, size=feats[s].shape[-2:], mode="nearest")], 1)
            f = self.fuse[str(s)](f)
            if s in self.strides:
                p = self.predict[str(s)](f)
                b, _, h, w = p.shape
                na, nc = self.num_anchors, self.class_anchors
                box_obj = p[:, :na * 5].reshape(b, na, 5, h, w).permute(0, 1, 3, 4, 2)
                cls = p[:, na * 5:].reshape(b, nc, -1, h, w)
                if self.num_group_logits:
                    cls = GroupedLogits(cls[:, :, :self.num_classes], cls[:, :, self.num_classes:],
                                        tuple(self.group_index))
                    # training reads the classes at the assigned cells only (the loss): the map
                    # of every class at every cell is made for inference alone
                    out[s] = (box_obj, cls if self.training else cls.full())
                else:
                    out[s] = (box_obj, cls.permute(0, 1, 3, 4, 2))
            if str(s) in self.lateral:
                x = self.lateral[str(s)](f)
        return out
