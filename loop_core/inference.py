"""Inference helpers: images in, oriented predictions out (``loop predict``, ``loop eval``,
``loop compare``, ``loop export``, the pose stage). Prediction never imports the training module.

``loop_core.train`` re-exports these names (``from loop_core.train import read_image`` still
works).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import torch

from loop_core import device as devices
from loop_core.data import read_image  # noqa: F401  (the image reader of every command)
from loop_core.wrapper import LoopWrapper


def bgr_to_tensor(image: np.ndarray, device=None) -> torch.Tensor:
    """HxWx3 uint8 BGR -> float32 (3,H,W) RGB in [0,1] (the detectors' input).

    :param device: where the tensor goes (default: the CPU); the uint8 image is copied there
        first (a quarter of the bytes) and converted on the device.
    """
    rgb = np.ascontiguousarray(image[:, :, ::-1])
    tensor = torch.from_numpy(rgb)
    if device is not None and torch.device(device).type != "cpu":
        tensor = tensor.to(device)
    return tensor.permute(2, 0, 1).float().div_(255.0)


@torch.no_grad()
def predict_oriented(model: torch.nn.Module, wrapper: LoopWrapper, images: Iterable[np.ndarray],
                     batch_size: int = 8, refine: bool = True, views=None) -> list[dict]:
    """Oriented predictions of a detector for BGR uint8 images (one dict per image).

    :param refine: run the wrapper's pose stage (when it has one) on each image.
    :param views: the views each image is also seen in (:mod:`loop_core.views`); ``None``: the
        wrapper's (``wrapper.config.views``), ``()``: the image alone.
    """
    return predict_oriented_ways(model, wrapper, images, batch_size, (refine,), views)[refine]


@torch.no_grad()
def predict_oriented_ways(model: torch.nn.Module, wrapper: LoopWrapper,
                          images: Iterable[np.ndarray], batch_size: int = 8,
                          refines: tuple[bool, ...] = (True, False), views=None
                          ) -> dict[bool, list[dict]]:
    """:func:`predict_oriented` with and without the pose stage from one run of the detector:
    ``{refine: one prediction dict per image}`` for each of ``refines``.

    With ``wrapper.config.views`` the detector also sees each of those views of every image
    (:mod:`loop_core.views`); their boxes are mapped back and fused with the image's own, and
    the pose stage refines the fused boxes on the image itself.
    """
    model.eval()
    device = devices.model_device(model)
    out = {refine: [] for refine in refines}
    batch = []

    def detect(images):
        return [(raw["boxes"].cpu().numpy(), raw["labels"].cpu().numpy(), raw["scores"].cpu().numpy())
                for raw in model([bgr_to_tensor(im, device) for im in images])]

    def flush():
        for refine, preds in wrapper.predict_views(batch, detect, views, refines).items():
            out[refine] += preds
        batch.clear()

    for image in images:
        batch.append(image)
        if len(batch) == batch_size:
            flush()
    if batch:
        flush()
    return out
