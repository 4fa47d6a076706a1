"""A tiny labelled dataset written to disk in seconds: for tests, examples and smoke runs.

``make_toy_dataset(root)`` draws a few small images (coloured parts on a grey table, one filled
oriented box per instance) with OpenCV, writes them in the native layout and returns the
:class:`Dataset` (already saved as ``root/dataset.yaml``). Deterministic for a given seed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from loop_core.data.formats import native
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
from loop_core.geometry import obb_to_corners
from loop_core.io import atomic_write_bytes

TOY_CLASSES = (
    ClassInfo("glue", 2.5, symmetry=1, textured=True),
    ClassInfo("clip", 1.0, symmetry=4, textured=False),
    ClassInfo("nut", 1.0, symmetry=0, textured=False),
)
_COLOURS = ((40, 160, 230), (200, 90, 40), (60, 200, 90))  # BGR, one per class


def make_toy_dataset(root: str | Path, scenes: int = 2, frames: int = 3, size=(64, 48),
                     instances: int = 3, seed: int = 0, ext: str = "png") -> Dataset:
    """Write and return a small native dataset under ``root``.

    :param scenes: number of scenes (``toy_00``, ...); the first has ``split: train``, the
        others ``split: simple``.
    :param frames: frames per scene.
    :param size: image ``(width, height)`` in pixels.
    :param instances: boxes per frame; one in three is marked partly visible (0.3).
    :param ext: image file extension (``png`` is lossless, ``jpg`` small).
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    width, height = size
    out = []
    for si in range(scenes):
        name = f"toy_{si:02d}"
        scene = Scene(name, meta={"split": "train" if si == 0 else "simple", "background": "grey"})
        for fi in range(frames):
            cls = rng.integers(0, len(TOY_CLASSES), instances)
            h = rng.uniform(4.0, 10.0, instances)
            w = h * np.array([TOY_CLASSES[c].ratio for c in cls])
            cx = rng.uniform(0.2, 0.8, instances) * width
            cy = rng.uniform(0.2, 0.8, instances) * height
            theta = rng.uniform(0.0, 2.0 * np.pi, instances)
            obb = np.column_stack([cx, cy, w, h, theta])
            vis = np.where(np.arange(instances) % 3 == 2, 0.3, 1.0)
            img = np.full((height, width, 3), 128, np.uint8)
            img += rng.integers(0, 20, img.shape, dtype=np.uint8)
            for box, c in zip(obb_to_corners(obb), cls):
                cv2.fillConvexPoly(img, np.round(box).astype(np.int32), _COLOURS[c])
            rel = native.image_path(name, fi, ext)
            ok, data = cv2.imencode(f".{ext}", img)
            if not ok:
                raise RuntimeError(f"OpenCV cannot encode .{ext} images")
            atomic_write_bytes(root / rel, data.tobytes())
            scene.frames.append(Frame(rel, width, height, obb, cls, vis))
        out.append(scene)
    dataset = Dataset(list(TOY_CLASSES), out, root, "toy")
    native.write_dataset(dataset, root)
    return dataset
