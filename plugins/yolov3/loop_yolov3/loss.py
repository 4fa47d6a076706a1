"""Box decoding and the YOLOv3 loss (objectness BCE, class BCE, box loss).

Conventions: the prediction of stride ``s`` is a pair ``(box_obj, cls)``: ``box_obj``
``(B, A, H, W, 5)`` raw ``(tx, ty, tw, th, to)`` and ``cls`` ``(B, A_c, H, W, C)`` raw class logits
(``A_c`` is ``A``, or 1 when the anchors of a cell share their classes); its boxes are ``cx = (sigmoid(tx) + gx) * s``,
``w = anchor_w * exp(tw)`` (same for y, h), in network-input pixels. ``anchors`` is the
``(L * A, 2)`` tensor of all anchors, the ``A`` of the finest stride first.

Assignment (YOLOv3): each ground truth goes to the one anchor, over all strides, whose shape best
matches its size (IoU of the two boxes centred together), in the grid cell holding its centre. That
anchor learns objectness 1, the box and the class; predictions that overlap a ground truth by more
than ``ignore_iou`` without being assigned are left out of the objectness loss; every other
prediction learns objectness 0.

Centre term (``weights["xy"] > 0``): the GIoU of a large box hardly changes when its centre moves
by a fraction of a cell (a 100 px box, 8 px cell: at most 0.08), so a short training leaves the
offsets near the cell centre and every centre snaps to it (up to half a cell off: 6 image px for
the default detector, more than the servo's 4 px alignment test). ``loss_xy`` adds, per positive,
the Bernoulli KL divergence between the wanted offset in the cell ``frac`` in ``[0, 1)`` and
``sigmoid(tx)`` (and the same in y): zero for the right centre, gradient ``sigmoid(tx) - frac``
in logit space whatever the box size.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F
from torchvision.ops import box_iou, generalized_box_iou_loss

from loop_yolov3.model import GroupedLogits

MAX_EXP = 8.0  # clamp of tw, th before exp (a box at most e^8 times its anchor)
DEFAULT_WEIGHTS = {"box": 2.0, "obj": 1.0, "cls": 1.0, "xy": 0.0}


def grid_xy(h: int, w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell column and row indices, each ``(H, W)`` float."""
    gy, gx = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                            torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    return gx, gy


def decode_boxes(p: torch.Tensor, stride: int, anchors: torch.Tensor) -> torch.Tensor:
    """Boxes of one prediction map.

    :param p: ``(B, A, H, W, >=4)`` raw outputs.
    :param anchors: ``(A, 2)`` anchor sizes of this stride (network pixels).
    :return: ``(B, A, H, W, 4)`` xyxy boxes in network-input pixels.
    """
    _, _, h, w, _ = p.shape
    gx, gy = grid_xy(h, w, p.device)
    cx = (torch.sigmoid(p[..., 0]) + gx) * stride
    cy = (torch.sigmoid(p[..., 1]) + gy) * stride
    aw = anchors[:, 0].view(1, -1, 1, 1)
    ah = anchors[:, 1].view(1, -1, 1, 1)
    bw = aw * torch.exp(p[..., 2].clamp(max=MAX_EXP))
    bh = ah * torch.exp(p[..., 3].clamp(max=MAX_EXP))
    return torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], -1)


def decode_positives(pos: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor, stride: int,
                     anchors: torch.Tensor) -> torch.Tensor:
    """Boxes of selected predictions: ``pos`` (P, >=4) raw, cells ``gx, gy`` (P,), ``anchors``
    (P, 2) -> (P, 4) xyxy network pixels (the same formula as :func:`decode_boxes`)."""
    cx = (torch.sigmoid(pos[:, 0]) + gx) * stride
    cy = (torch.sigmoid(pos[:, 1]) + gy) * stride
    bw = anchors[:, 0] * torch.exp(pos[:, 2].clamp(max=MAX_EXP))
    bh = anchors[:, 1] * torch.exp(pos[:, 3].clamp(max=MAX_EXP))
    return torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], -1)


def _wh_iou(wh: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """``(N, 2)`` x ``(K, 2)`` -> ``(N, K)`` IoU of centred boxes."""
    inter = torch.minimum(wh[:, None, 0], anchors[None, :, 0]) * torch.minimum(
        wh[:, None, 1], anchors[None, :, 1])
    return inter / (wh[:, None].prod(-1) + anchors[None].prod(-1) - inter)


def assign_targets(targets: list[dict], anchors: torch.Tensor, strides, shapes) -> list[dict]:
    """Per stride, the positive predictions and what they must learn.

    :param targets: per image ``{"boxes": (N, 4) xyxy network pixels, "labels": (N,) int64}``.
    :param anchors: ``(L * A, 2)``.
    :param strides: the ``L`` strides, ascending.
    :param shapes: per stride the map's ``(H, W)``.
    :return: per stride ``{"index": (P, 4) long (b, a, gy, gx), "boxes": (P, 4), "labels": (P,)}``;
        when two ground truths claim the same prediction the later one keeps it.
    """
    num_a = anchors.shape[0] // len(strides)
    device = anchors.device
    boxes = torch.cat([t["boxes"].reshape(-1, 4) for t in targets]).to(device, torch.float32)
    labels = torch.cat([t["labels"].reshape(-1) for t in targets]).to(device, torch.long)
    batch = torch.cat([torch.full((len(t["boxes"]),), i, dtype=torch.long, device=device)
                       for i, t in enumerate(targets)])
    wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1e-3)
    best = (_wh_iou(wh, anchors).argmax(1) if len(boxes)
            else torch.zeros(0, dtype=torch.long, device=device))
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    out = []
    for level, (stride, (h, w)) in enumerate(zip(strides, shapes)):
        sel = torch.nonzero(best // num_a == level).flatten()
        a = best[sel] % num_a
        gx = (centre[sel, 0] / stride).floor().long().clamp(0, w - 1)
        gy = (centre[sel, 1] / stride).floor().long().clamp(0, h - 1)
        index = torch.stack([batch[sel], a, gy, gx], 1)
        if len(sel):
            flat = ((index[:, 0] * num_a + index[:, 1]) * h + index[:, 2]) * w + index[:, 3]
            uniq, inverse = torch.unique(flat, return_inverse=True)
            keep = torch.zeros(len(uniq), dtype=torch.long, device=device).scatter_(
                0, inverse, torch.arange(len(flat), device=device))
            sel, index = sel[keep], index[keep]
        out.append({"index": index, "boxes": boxes[sel], "labels": labels[sel]})
    return out


def centre_offsets(boxes: torch.Tensor, index: torch.Tensor, stride: int) -> torch.Tensor:
    """Where the centres of ``boxes`` (P, 4) xyxy network px lie in their cells ``index`` (P, 4)
    ``(b, a, gy, gx)``: (P, 2) ``(fx, fy)`` in ``[0, 1]``."""
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2 / stride
    return (centre - torch.stack([index[:, 3], index[:, 2]], 1).float()).clamp(0.0, 1.0)


def offset_kl(logits: torch.Tensor, frac: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Bernoulli KL divergence ``KL(frac || sigmoid(logits))`` (elementwise, same shape): BCE with
    logits minus the entropy of ``frac``, so 0 exactly when ``sigmoid(logits) == frac``."""
    f = frac.clamp(eps, 1.0 - eps)
    entropy = -(f * torch.log(f) + (1.0 - f) * torch.log1p(-f))
    return F.binary_cross_entropy_with_logits(logits, frac, reduction="none") - entropy


def _mse_box_loss(p, boxes, stride, anchors_pos, index, image_area):
    """YOLOv3's original box loss: squared error on (sigmoid(tx), sigmoid(ty), tw, th), weighted by
    ``2 - w * h / image_area`` so small boxes count more."""
    frac = centre_offsets(boxes, index, stride)
    wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1e-3)
    twh = torch.log(wh / anchors_pos)
    weight = 2.0 - wh.prod(1) / image_area
    err = ((torch.sigmoid(p[:, :2]) - frac) ** 2).sum(1) + ((p[:, 2:4] - twh) ** 2).sum(1)
    return (weight * err).sum()


def yolo_loss(preds: dict[int, tuple], targets: list[dict], anchors: torch.Tensor,
              num_classes: int, ignore_iou: float = 0.5, box_loss: str = "giou",
              weights: dict | None = None) -> dict[str, torch.Tensor]:
    """The YOLOv3 loss of one batch.

    :param preds: ``{stride: (box_obj (B, A, H, W, 5), cls (B, A_c, H, W, C))}`` raw outputs;
        ``cls`` may be a :class:`~loop_yolov3.model.GroupedLogits` (the head in training mode
        with class groups), read at the assigned cells only.
    :param targets: per image ``boxes`` (N, 4) xyxy network pixels and ``labels`` (N,) in 0..C-1.
    :param anchors: ``(L * A, 2)`` anchors, finest stride first.
    :param box_loss: ``giou`` (1 - generalised IoU of the decoded box) or ``mse`` (YOLOv3's).
    :param weights: multipliers ``{"box", "obj", "cls", "xy"}`` of the terms (missing keys take
        :data:`DEFAULT_WEIGHTS`; ``xy`` is the centre term of the module docstring).
    :return: ``{"loss_box", "loss_obj", "loss_cls"}`` (and ``"loss_xy"`` when its weight is > 0),
        scalars, each a sum over predictions divided by the number of positives (at least 1), so
        independent of the batch size.
    """
    if box_loss not in ("giou", "mse"):
        raise ValueError(f"detector.box_loss={box_loss!r}: choose one of giou, mse")
    w = {**DEFAULT_WEIGHTS, **(weights or {})}
    # in float32 under mixed precision too: box centres of a 416 px input need more than bf16's
    # 8 bits (a no-op for float32 maps)
    preds = {s: (p.float(), pc.float()) for s, (p, pc) in preds.items()}
    strides = sorted(preds)
    num_a = anchors.shape[0] // len(strides)
    shapes = [tuple(preds[s][0].shape[2:4]) for s in strides]
    assigned = assign_targets(targets, anchors, strides, shapes)
    num_pos = max(1, sum(len(a["labels"]) for a in assigned))
    zero = sum(p.sum() + pc.sum() for p, pc in preds.values()) * 0.0
    l_box, l_obj, l_cls, l_xy = zero, zero, zero, zero
    for level, s in enumerate(strides):
        (p, pc), asg = preds[s], assigned[level]
        anc = anchors[level * num_a:(level + 1) * num_a]
        b, a, gy, gx = asg["index"].unbind(1) if len(asg["index"]) else (None,) * 4
        obj_target = torch.zeros(p.shape[:4], device=p.device)
        obj_weight = torch.ones_like(obj_target)
        with torch.no_grad():  # ignore: unassigned predictions that already fit a ground truth
            decoded = decode_boxes(p, s, anc)
            for i, t in enumerate(targets):
                if len(t["boxes"]):
                    iou = box_iou(decoded[i].reshape(-1, 4), t["boxes"].to(p.device).float())
                    obj_weight[i].view(-1)[iou.max(1).values > ignore_iou] = 0.0
        if b is not None:
            obj_target[b, a, gy, gx] = 1.0
            obj_weight[b, a, gy, gx] = 1.0
            pos = p[b, a, gy, gx]
            if box_loss == "giou":
                l_box = l_box + generalized_box_iou_loss(
                    decode_positives(pos, gx, gy, s, anc[a]), asg["boxes"], reduction="sum")
            else:
                image_area = float(p.shape[2] * p.shape[3] * s * s)
                l_box = l_box + _mse_box_loss(pos, asg["boxes"], s, anc[a], asg["index"],
                                              image_area)
            if w["xy"] > 0:
                frac = centre_offsets(asg["boxes"], asg["index"], s)
                l_xy = l_xy + offset_kl(pos[:, :2], frac).sum()
            onehot = F.one_hot(asg["labels"], num_classes).to(pos.dtype)
            a_c = a if pc.shape[1] > 1 else torch.zeros_like(a)
            pos_cls = pc.at(b, a_c, gy, gx) if isinstance(pc, GroupedLogits) else pc[b, a_c, gy, gx]
            l_cls = l_cls + F.binary_cross_entropy_with_logits(pos_cls, onehot, reduction="sum")
        l_obj = l_obj + F.binary_cross_entropy_with_logits(
            p[..., 4], obj_target, weight=obj_weight, reduction="sum")
    out = {"loss_box": w["box"] * l_box / num_pos, "loss_obj": w["obj"] * l_obj / num_pos,
           "loss_cls": w["cls"] * l_cls / num_pos}
    if w["xy"] > 0:
        out["loss_xy"] = w["xy"] * l_xy / num_pos
    return out

