"""Helpers for testing detector plugins (ours and third parties'): tiny detection data.

Importing this module has no side effects; it needs torch (a detector plugin's own dependency).
"""

from __future__ import annotations

import numpy as np


def rectangles(n: int, h: int = 96, w: int = 128, num_classes: int = 3, seed: int = 0,
               size: tuple[int, int] = (20, 48)):
    """``n`` grey images with 1-2 coloured rectangles each; the colour is the class.

    :param size: ``(low, high)`` side lengths of the rectangles in pixels.
    :return: ``(images, targets)`` in torchvision's detection contract: float32 ``(3,h,w)``
        tensors in ``[0,1]`` and ``{"boxes": (N,4) xyxy, "labels": (N,) int64}`` dicts.
    """
    import torch

    rng = np.random.default_rng(seed)
    colours = np.random.default_rng(99).uniform(0, 1, (num_classes, 3))
    images, targets = [], []
    for _ in range(n):
        img = np.full((3, h, w), 0.4)
        boxes, labels = [], []
        for _ in range(rng.integers(1, 3)):
            c = int(rng.integers(num_classes))
            bw, bh = rng.integers(size[0], size[1], 2)
            x, y = rng.integers(0, w - bw), rng.integers(0, h - bh)
            img[:, y:y + bh, x:x + bw] = colours[c][:, None, None]
            boxes.append([x, y, x + bw, y + bh])
            labels.append(c)
        images.append(torch.tensor(img, dtype=torch.float32))
        targets.append({"boxes": torch.tensor(boxes, dtype=torch.float32),
                        "labels": torch.tensor(labels, dtype=torch.int64)})
    return images, targets
