"""A tiny labelled dataset made on the fly (coloured plates with a heading notch), for tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from loop_core.data.formats import native
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
from loop_core.geometry import obb_to_corners

CLASSES = [ClassInfo("plate", 2.0, 1, False), ClassInfo("tile", 1.0, 1, True)]
COLOURS = [(40, 90, 220), (200, 160, 30)]


def draw_toy_part(image: np.ndarray, box: np.ndarray, colour) -> None:
    """A toy part in place: ``box`` (5,) filled with ``colour``, a white notch towards its
    heading."""
    pts = np.round(obb_to_corners(box)[0]).astype(np.int32)
    cv2.fillPoly(image, [pts], colour)
    tip = np.round(box[:2] + 0.35 * box[2] * np.array([np.cos(box[4]), np.sin(box[4])]))
    cv2.circle(image, tuple(int(v) for v in tip), 3, (255, 255, 255), -1)


def toy_frame(root: Path, scene: str, index: int, image: np.ndarray, rng: np.random.Generator,
              left=(32.0, 48.0), right=(92.0, 48.0), jitter=(4.0, 4.0)) -> Frame:
    """A plate near ``left`` and a tile near ``right`` (centres jittered by up to ``jitter`` px,
    headings uniform) drawn on ``image`` (the table, BGR uint8), written as frame ``index`` of
    ``scene`` under ``root``; its :class:`Frame`."""
    jx, jy = jitter
    obb = np.array([[left[0] + rng.uniform(-jx, jx), left[1] + rng.uniform(-jy, jy), 40, 20,
                     rng.uniform(0, 2 * np.pi)],
                    [right[0] + rng.uniform(-jx, jx), right[1] + rng.uniform(-jy, jy), 24, 24,
                     rng.uniform(0, 2 * np.pi)]])
    for c, box in enumerate(obb):
        draw_toy_part(image, box, COLOURS[c])
    rel = native.image_path(scene, index)
    (root / rel).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / rel), image)
    return Frame(rel, image.shape[1], image.shape[0], obb, [0, 1])


def make_toy_dataset(root: Path, scenes: int = 2, frames: int = 6, size=(128, 96),
                     seed: int = 0) -> Dataset:
    """``scenes`` scenes of ``frames`` frames, two parts each, written in the native format."""
    rng = np.random.default_rng(seed)
    width, height = size
    out = []
    for s in range(scenes):
        name = f"toy_{s:02d}"
        split = "train" if s < scenes - 1 else "simple"
        fr = []
        for i in range(frames):
            image = np.full((height, width, 3), 235, np.uint8)
            fr.append(toy_frame(root, name, i, image, rng))
        out.append(Scene(name, fr, {"split": split, "background": "homogeneous"}))
    dataset = Dataset(CLASSES, out, root, "toy")
    native.write_dataset(dataset)
    return dataset


def register_fcos_tiny(name: str) -> None:
    """Register the fixture plugin's FCOS detector under ``name`` in the default registry (once
    per process) and train on 2 torch threads: what the training tests share."""
    import torch
    from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny

    from loop_core.plugins import default_registry

    registry = default_registry()
    if name not in registry:
        registry.add(name, build_fcos_tiny, CONFIG)
    torch.set_num_threads(2)


def fcos_tiny_setup(toy: Dataset, name: str, step: float = 30.0):
    """``(codec, wrapper, meta)`` for the fixture FCOS detector registered as ``name`` on ``toy``
    (angle step ``step`` degrees, every score kept): what the training tests build a model from."""
    from loop_fcos_tiny.plugin import CONFIG

    from loop_core.codec import AngleCodec
    from loop_core.model_io import make_meta
    from loop_core.wrapper import LoopWrapper

    codec = AngleCodec(toy.num_classes, step_deg=step, symmetry=toy.symmetry)
    wrapper = LoopWrapper(codec, toy.ratios, {"score_threshold": 0.0})
    meta = make_meta({**CONFIG, "name": name, "kind": "detector"}, codec, toy.classes, wrapper)
    return codec, wrapper, meta
