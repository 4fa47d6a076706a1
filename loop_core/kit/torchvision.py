"""For plugins that wrap a torchvision detector: its class 0 is the background, LOOP's is not.

LOOP's detector contract numbers the (expanded) classes ``0..num_classes-1``; torchvision's
detection models are built with ``num_classes + 1`` and reserve label 0 for the background.
"""

from __future__ import annotations

import torch


def to_torchvision_targets(targets, num_classes: int) -> list[dict]:
    """LOOP targets -> torchvision's: labels shifted past the background, boxes float32 ``(N,4)``.

    :raises ValueError: a label outside ``0..num_classes-1``.
    """
    shifted = []
    for t in targets:
        labels = t["labels"].to(torch.int64)
        if len(labels) and (labels.min() < 0 or labels.max() >= num_classes):
            raise ValueError(f"target labels must be in 0..{num_classes - 1}")
        shifted.append({"boxes": t["boxes"].to(torch.float32).reshape(-1, 4),
                        "labels": labels + 1})
    return shifted


def from_torchvision_outputs(outputs) -> list[dict]:
    """torchvision's per-image outputs -> LOOP's (labels back to ``0..num_classes-1``)."""
    return [{"boxes": o["boxes"], "labels": o["labels"] - 1, "scores": o["scores"]}
            for o in outputs]
