"""Small labelled videos for the tests of `loop label` (tests/labeling/test_runner.py,
tests/test_io.py): a clip's frames as an image folder per video, and its frame 0's labels as the
first labels of each."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from loop_core.data.formats import native
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene

CLASSES = [ClassInfo("glue", 2.0), ClassInfo("clip", 1.5, symmetry=2)]


def first_labels(root: Path, names, clip, classes=CLASSES) -> Path:
    """A native dataset of frame 0 of ``clip`` (image and boxes) once per video of ``names``."""
    root.mkdir(parents=True, exist_ok=True)
    image, obb = clip[0]
    h, w = image.shape[:2]
    scenes = []
    for name in names:
        cv2.imwrite(str(root / f"{name}_000.jpg"), image)
        scenes.append(Scene(name, [Frame(f"{name}_000.jpg", w, h, obb, np.arange(len(obb)) % 2)]))
    native.write_dataset(Dataset(classes, scenes, root))
    return root


def video_folders(root: Path, names, clip) -> Path:
    """The frames of ``clip`` as an image folder ``root/<name>`` per video of ``names``."""
    for name in names:
        (root / name).mkdir(parents=True)
        for i, (frame, _) in enumerate(clip):
            cv2.imwrite(str(root / name / f"frame_{i}.png"), frame)
    return root
