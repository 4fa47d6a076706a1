"""From raw YOLOv3 maps to detections: decode, score threshold, per-class NMS, top-k."""

from __future__ import annotations

import torch
from torchvision.ops import batched_nms

from loop_yolov3.loss import decode_boxes

PRE_NMS_TOPK = 4000  # candidates per image kept (by score) before NMS


def flatten_predictions(preds: dict[int, torch.Tensor], anchors: torch.Tensor):
    """All predictions of a batch in one tensor per image.

    :param preds: ``{stride: (box_obj (B, A, H, W, 5), cls (B, A_c, H, W, C))}`` raw outputs;
        strides ascending match the anchor order.
    :param anchors: ``(L * A, 2)``.
    :return: ``boxes (B, M, 4)`` xyxy network pixels, ``obj_logit (B, M)``, ``cls_logit (B, M, C)``.
    """
    strides = sorted(preds)
    num_a = anchors.shape[0] // len(strides)
    boxes, obj, cls = [], [], []
    for level, s in enumerate(strides):
        p, pc = preds[s]
        bsz = p.shape[0]
        boxes.append(decode_boxes(p, s, anchors[level * num_a:(level + 1) * num_a]).reshape(bsz, -1, 4))
        obj.append(p[..., 4].reshape(bsz, -1))
        cls.append(pc.expand(-1, p.shape[1], -1, -1, -1).reshape(bsz, -1, pc.shape[-1]))
    return torch.cat(boxes, 1), torch.cat(obj, 1), torch.cat(cls, 1)


def select_detections(boxes: torch.Tensor, obj_logit: torch.Tensor, cls_logit: torch.Tensor,
                      score_threshold: float, nms_iou: float, max_detections: int,
                      multi_label: bool = False) -> dict[str, torch.Tensor]:
    """Detections of one image: score = sigmoid(objectness) * sigmoid(class logit).

    :param boxes: ``(M, 4)``; ``obj_logit`` ``(M,)``; ``cls_logit`` ``(M, C)``.
    :param multi_label: keep every class whose score passes the threshold (else only the best).
    :return: ``{"boxes": (N, 4) float, "labels": (N,) int64, "scores": (N,) float}``, by score
        descending, ``N <= max_detections``; NMS is per class (``torchvision.ops.batched_nms``).
    """
    obj = torch.sigmoid(obj_logit)
    keep = torch.nonzero(obj > score_threshold).flatten()  # score <= obj: a cheap first cut
    if len(keep) > PRE_NMS_TOPK:
        keep = keep[obj[keep].topk(PRE_NMS_TOPK).indices]
    probs = torch.sigmoid(cls_logit[keep]) * obj[keep, None]
    if multi_label:
        row, label = torch.nonzero(probs > score_threshold, as_tuple=True)
        scores = probs[row, label]
    else:
        scores, label = probs.max(1)
        row = torch.nonzero(scores > score_threshold).flatten()
        scores, label = scores[row], label[row]
    cand = boxes[keep][row]
    if len(scores) > PRE_NMS_TOPK:
        top = scores.topk(PRE_NMS_TOPK).indices
        cand, scores, label = cand[top], scores[top], label[top]
    kept = batched_nms(cand, scores, label, nms_iou)[:max_detections]
    return {"boxes": cand[kept], "labels": label[kept].long(), "scores": scores[kept]}
