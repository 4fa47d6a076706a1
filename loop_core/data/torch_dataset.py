"""A torch ``Dataset`` view of a LOOP :class:`~loop_core.data.model.Dataset` (no angle logic).

Each item is ``(image, target)``:

* ``image``: ``torch.float32`` tensor ``(3, H, W)``, RGB, values in ``[0, 1]``;
* ``target``: ``{"obb": (N, 5) float64 numpy (LOOP convention, pixels), "cls": (N,) int64 numpy,
  "visibility": (N,) float64 numpy, "image_id": int (index in this view), "path": str (image
  file), "scene": str}``, keeping the instances whose visibility is at least the threshold.

The OBBs stay numpy float64 on purpose: the LOOP wrapper turns them into axis-aligned boxes and
angle-expanded classes (``codec.o2u``) before a detector sees them, and the geometry is numpy.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from loop_core.data.errors import FormatError
from loop_core.data.model import Dataset

Transform = Callable[[torch.Tensor, dict], "tuple[torch.Tensor, dict]"]


def load_image(path, width: int | None = None, height: int | None = None) -> torch.Tensor:
    """An image file as a ``(3, H, W)`` float32 RGB tensor in ``[0, 1]``.

    :param width, height: the size the labels expect; a different size is an error.
    :raises FormatError: when the file is missing, unreadable, of the wrong size or over
        ``MAX_IMAGE_PIXELS`` (``loop_core.data.formats._common``).
    """
    from loop_core.data.formats._common import read_color_image

    bgr = read_color_image(path)
    if bgr is None:
        raise FormatError(path, None, "image is missing or cannot be decoded",
                          "restore the image or remove its frame from the labels")
    if width is not None and height is not None and bgr.shape[:2] != (height, width):
        raise FormatError(path, None, f"image is {bgr.shape[1]}x{bgr.shape[0]} but its labels say "
                          f"{width}x{height}", "relabel the frame or restore the original image")
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    return torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)


class OBBDataset(TorchDataset):
    """Frames of ``dataset`` (all scenes, or the named ones in that order) as torch items.

    :param dataset: the LOOP dataset.
    :param scenes: scene names to include (``None``: every scene).
    :param visibility_threshold: keep instances with ``visibility >= threshold``.
    :param transform: optional ``transform(image, target) -> (image, target)`` applied last
        (e.g. augmentation that moves the boxes with the image).
    """

    def __init__(self, dataset: Dataset, scenes: Sequence[str] | None = None,
                 visibility_threshold: float = 0.5, transform: Transform | None = None):
        if not 0.0 <= visibility_threshold <= 1.0:
            raise ValueError(f"visibility_threshold must lie in [0, 1], got {visibility_threshold}")
        self.dataset = dataset
        chosen = dataset.scenes if scenes is None else [dataset.scene(n) for n in scenes]
        self.items = [(s.name, f) for s in chosen for f in s.frames]
        self.visibility_threshold = float(visibility_threshold)
        self.transform = transform

    @property
    def num_classes(self) -> int:
        return self.dataset.num_classes

    @property
    def class_names(self) -> list[str]:
        return self.dataset.class_names

    def __len__(self) -> int:
        return len(self.items)

    def target(self, index: int) -> dict:
        """The target of item ``index`` without loading its image."""
        scene, frame = self.items[index]
        kept = frame.visible(self.visibility_threshold)
        return {"obb": kept.obb.copy(), "cls": kept.cls.copy(), "visibility": kept.visibility.copy(),
                "image_id": int(index), "path": str(self.dataset.image_path(frame)), "scene": scene}

    def __getitem__(self, index: int):
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} frames")
        index = index % len(self)
        frame = self.items[index][1]
        target = self.target(index)
        image = load_image(target["path"], frame.width, frame.height)
        if self.transform is not None:
            image, target = self.transform(image, target)
        return image, target


def collate(batch):
    """Detection batches: ``[(image, target), ...] -> (list of images, list of targets)``.

    Images keep their own sizes (no stacking); pass as ``DataLoader(..., collate_fn=collate)``.
    """
    images = [item[0] for item in batch]
    targets = [item[1] for item in batch]
    return images, targets
