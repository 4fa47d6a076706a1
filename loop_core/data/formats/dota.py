"""DOTA v1 text labels (one file per image), read and written.

Layout: a folder with ``images/`` and ``labelTxt/`` (one scene, named after the folder), or a
folder of scene folders each holding both (DOTA's ``train/``/``val/`` layout; LOOP writes this
one, a scene per folder)::

    <scene>/images/P0001.png
    <scene>/labelTxt/P0001.txt
    loop.yaml                    LOOP's sidecar (class table, scene meta); optional

A label file has optional header lines ``imagesource:...`` and ``gsd:...``, then one box per
line: ``x1 y1 x2 y2 x3 y3 x4 y4 classname difficult`` (pixels; ``difficult`` may be left out).
The first edge ``(x1, y1) -> (x2, y2)`` is the heading (``loop_core.geometry.corners_to_obb``),
and LOOP writes the corners in its own order ``p0..p3``, so a heading survives a round trip.

DOTA has no class table: pass ``classes=`` (a class file of one name per line, a LOOP
``dataset.yaml``, a list, a Dataset), or rely on ``loop.yaml``; failing both, the names met in the
labels, sorted, with ratios measured from the boxes. ``difficult 1`` reads as visibility 0 (so the
default visibility threshold 0.5 leaves it out, as DOTA's evaluation ignores it); writing marks
``difficult`` the boxes whose visibility is below 0.5. The image size is read from the image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from loop_core.data.errors import FormatError
from loop_core.data.formats._common import (IMAGE_EXTENSIONS, SIDECAR_FILE, RawFrame, RawScene,
                                            WritePlan, check_boxes, check_writable, find_image,
                                            finish, fmt, image_size, parse_floats, read_sidecar,
                                            read_text, relpath, sidecar_text, unique_names)
from loop_core.data.model import Dataset
from loop_core.geometry import corners_to_obb, obb_to_corners

NAME = "dota"
LABELS = "labelTxt"
IMAGES = "images"
HEADER_KEYS = ("imagesource", "gsd")


def parse_label_file(path: Path) -> tuple[list[str], np.ndarray, np.ndarray, list[int]]:
    """One DOTA label file -> ``(names, obb (N,5), difficult (N,) int, lines)``."""
    text = read_text(path)
    names, corners, difficult, lines = [], [], [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        key = tokens[0].split(":", 1)[0].lower()
        if ":" in tokens[0] and key in HEADER_KEYS:
            if corners:
                raise FormatError(path, lineno, f"header line {key!r} after the boxes",
                                  "header lines (imagesource:, gsd:) go first")
            continue
        if len(tokens) not in (9, 10):
            raise FormatError(path, lineno, f"expected `x1 y1 x2 y2 x3 y3 x4 y4 classname "
                              f"difficult` (10 fields), got {len(tokens)} fields",
                              "fix or delete the line; the file may be truncated")
        corners.append(parse_floats(tokens[:8], path, lineno, "corner"))
        names.append(tokens[8])
        flag = tokens[9] if len(tokens) == 10 else "0"
        if flag not in ("0", "1"):
            raise FormatError(path, lineno, f"difficult must be 0 or 1, got {flag!r}")
        difficult.append(int(flag))
        lines.append(lineno)
    obb = corners_to_obb(np.array(corners).reshape(-1, 4, 2)).reshape(-1, 5)
    check_boxes(obb, path, lines)
    return names, obb, np.array(difficult, dtype=np.int64), lines


def _read_frame(label: Path, images: Path, root: Path) -> RawFrame:
    names, obb, difficult, lines = parse_label_file(label)
    image = find_image(images, label.stem)
    if image is None:
        raise FormatError(label, None, f"no image {label.stem}.<{'|'.join(e[1:] for e in IMAGE_EXTENSIONS)}> "
                          f"in {images}", "restore the image or delete this label file")
    size = image_size(image)
    if size is None:
        raise FormatError(label, None, f"image {image} cannot be read", "restore the image")
    return RawFrame(relpath(image, root), size[0], size[1], label, names, obb,
                    np.where(difficult == 1, 0.0, 1.0), lines)


def _scene_dirs(root: Path) -> list[Path]:
    if (root / LABELS).is_dir():
        return [root]
    return sorted(d for d in root.iterdir() if (d / LABELS).is_dir())


def read(path, classes=None) -> Dataset:
    """Read a DOTA folder (see the module docstring), or a single label file (its one image).

    :param classes: the class table (a class file, names, ClassInfo rows or a Dataset); see the
        module docstring for what happens without it.
    """
    path = Path(path)
    if path.is_file():
        scene_dir = path.parent.parent
        # a written export keeps loop.yaml one level up, beside the scene folders
        root = scene_dir.parent if (scene_dir.parent / SIDECAR_FILE).is_file() else scene_dir
        raws = [RawScene(scene_dir.name, [_read_frame(path, scene_dir / IMAGES, root)])]
    elif path.is_dir():
        root = path
        dirs = _scene_dirs(root)
        if not dirs:
            raise FormatError(root, None, f"no {LABELS}/ folder here or in its sub-folders",
                              f"point at a folder with {IMAGES}/ and {LABELS}/ (or scene folders of them)")
        raws = []
        for d in dirs:
            labels = sorted((d / LABELS).glob("*.txt"))
            raws.append(RawScene(d.name, [_read_frame(p, d / IMAGES, root) for p in labels]))
    else:
        raise FormatError(path, None, "no such file or folder", "check the path")
    return finish(raws, root, root.name, classes, None, read_sidecar(root))


def label_text(frame, class_names: list[str]) -> str:
    """The DOTA label file of one frame (corners in LOOP's order, heading first)."""
    corners = obb_to_corners(frame.obb).reshape(-1, 8)
    rows = [" ".join([fmt(v) for v in xy] + [class_names[int(c)], "1" if vis < 0.5 else "0"])
            for xy, c, vis in zip(corners, frame.cls, frame.visibility)]
    return "".join(r + "\n" for r in rows)


def write(dataset: Dataset, path, copy_images: bool = True) -> Path:
    """Write ``dataset`` as DOTA under ``path``: ``<scene>/images`` and ``<scene>/labelTxt``.

    Images are copied beside their labels (DOTA finds an image by its label's name), so
    ``copy_images=False`` is only for images already in place. The class table and scene meta
    go to ``loop.yaml``. Returns the folder.
    """
    root = Path(path)
    check_writable(dataset)
    plan = WritePlan(root)
    for s in dataset.scenes:
        plan.mkdir(root / s.name / LABELS)
        plan.mkdir(root / s.name / IMAGES)
        for f, name in zip(s.frames, unique_names(s.frames)):
            if copy_images:
                plan.copy(root / s.name / IMAGES / name, dataset.image_path(f))
            plan.text(root / s.name / LABELS / f"{Path(name).stem}.txt",
                      label_text(f, dataset.class_names))
    plan.meta(root / SIDECAR_FILE, sidecar_text(dataset))
    plan.commit(f"writing {NAME}")
    return root
