"""The pretraining corpus: procedural parts (:mod:`loop_core.synth.random_parts`) on every
table kind, under a room's light, written as a native LOOP dataset.

Each frame (640x480 by default) is a new table (:func:`loop_core.augment.table_canvas`: a crop
of a packaged photograph, or one of the generator's clutter, homogeneous, black and wood
families), 2-12 parts of random families, lengths (35-220 px) and turns placed where they
overlap no other, each casting a shadow away from one lamp (70% of the frames), then the lamp's
uneven light, blur and sensor noise (:func:`loop_core.augment.table_light`, 70%) and a JPEG
quality of 80-95. The class of a part is its family; its box is exact.

A frame depends only on ``(seed, index)``: the corpus is the same on every machine, and writing
it again after a kill redoes only the frames that are missing.

    python -m bench.pretrain     # writes the corpus, trains on it, exports the weights
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from loop_core.synth.random_parts import FAMILIES, random_sprite

TABLES = ("photo", "clutter", "homogeneous", "black", "wood")
LENGTH_PX = (35.0, 220.0)   # a part's length, log-uniform
PARTS = (2, 12)             # parts per frame, uniform inclusive


def corpus_frame(seed: int, index: int, size: tuple[int, int] = (640, 480)
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``index`` of the corpus of ``seed``: ``(image (H, W, 3) uint8 BGR, obb (N, 5) px,
    cls (N,) family indices)``."""
    from loop_core.augment import lamp_shadow, paste_instances, table_canvas, table_light

    rng = np.random.default_rng([int(seed), int(index)])
    w, h = size
    image = table_canvas(rng, (h, w), TABLES)
    lit = rng.random() < 0.7
    shadow = lamp_shadow(rng, (1.0, 7.0)) if lit else None
    obb, cls = np.zeros((0, 5)), np.zeros(0, np.int64)
    for _ in range(int(rng.integers(PARTS[0], PARTS[1] + 1))):
        family = int(rng.integers(len(FAMILIES)))
        length = float(np.exp(rng.uniform(*np.log(LENGTH_PX))))
        bgr, mask, box = random_sprite(rng, family, min(length, 0.8 * min(w, h)))
        image, obb, cls = paste_instances(
            image, obb, cls, bgr, box[None], np.array([family]), rng, max_count=1, tries=20,
            mask_of=lambda j, m=mask: (0, 0, m), shadow=shadow)
    if lit:
        image = table_light(image, rng)
    return image, obb, cls


def classes():
    """The corpus's class table: one class per family, symmetry order 1 (every family has a
    head/tail cue), ``ratio`` the median ``w / h`` of 200 drawn parts."""
    from loop_core.data.model import ClassInfo

    rng = np.random.default_rng(0)
    out = []
    for k, name in enumerate(FAMILIES):
        ratios = [b[2] / b[3] for b in (random_sprite(rng, k, 100.0)[2] for _ in range(200))]
        out.append(ClassInfo(name, float(np.median(ratios)), symmetry=1, textured=True))
    return out


def write_corpus(root: str | Path, frames: int = 3000, seed: int = 0, scene_size: int = 250,
                 size: tuple[int, int] = (640, 480), progress: bool = True) -> Path:
    """Write the corpus's ``frames`` frames under ``root`` as a native dataset (scenes of
    ``scene_size`` frames, split ``train``); frames already written are kept (a killed write
    resumes). Returns the ``dataset.yaml`` path."""
    from loop_core.data.formats.native import write
    from loop_core.data.model import Dataset, Frame, Scene
    from tqdm import tqdm

    from loop_core.io import atomic_open, atomic_write_bytes

    root = Path(root)
    scenes = []
    bar = tqdm(total=frames, desc="pretraining corpus", unit="frame", disable=not progress)
    for s0 in range(0, frames, scene_size):
        name = f"corpus_{s0 // scene_size:03d}"
        made = []
        for i in range(s0, min(frames, s0 + scene_size)):
            rel = f"scenes/{name}/images/{i:06d}.jpg"
            cache = root / "labels" / f"{i:06d}.npz"
            if (root / rel).is_file() and cache.is_file():
                with np.load(cache) as z:
                    obb, cls = z["obb"], z["cls"]
            else:
                image, obb, cls = corpus_frame(seed, i, size)
                quality = int(np.random.default_rng([seed, i, 1]).integers(80, 96))
                ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
                atomic_write_bytes(root / rel, data.tobytes())
                with atomic_open(cache, "wb") as fh:
                    np.savez(fh, obb=obb, cls=cls)
            made.append(Frame(rel, size[0], size[1], obb, cls))
            bar.update(1)
        scenes.append(Scene(name, made, {"split": "train", "source": "loop_core.pretraining",
                                         "seed": int(seed)}))
    bar.close()
    return write(Dataset(classes(), scenes, root, "loop_pretrain"), root, copy_images=False)
