"""LOOP's native dataset format (documented in docs/formats.md, the README's section on it).

Layout of a dataset folder (image paths are relative to it)::

    dataset.yaml                     name, class table, scene list (human-readable)
    scenes/<scene>/images/000000.jpg
    scenes/<scene>/labels.jsonl      one JSON object per frame, in temporal order

``dataset.yaml``::

    format: loop-native
    version: 1
    name: demo
    classes:
      - {name: glue, ratio: 2.5, symmetry: 1, textured: true}
    scenes:
      - {name: wood_00, labels: scenes/wood_00/labels.jsonl, meta: {background: wood, split: train}}

A line of ``labels.jsonl``::

    {"image": "scenes/wood_00/images/000000.jpg", "width": 640, "height": 480,
     "instances": [{"class": "glue", "obb": [cx, cy, w, h, theta], "visibility": 1.0}]}

``obb`` follows LOOP's convention (pixels, theta in radians, ``loop_core.geometry``); classes are
named, so a class table can be reordered without touching the labels. Every write is atomic,
and ``write_dataset``/``write`` check and format everything before replacing the first file.
``read``/``write`` are the ``CORE_FORMATS`` entry points (a folder, ``dataset.yaml`` or one
``labels.jsonl``; a class table to re-index into; images copied to a new folder).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import yaml

from loop_core.data.errors import FormatError
from loop_core.data.formats._common import (WritePlan, check_folder_name, check_image_pixels,
                                            check_integer, check_relative, check_scene,
                                            check_unique_images, check_writable, image_size,
                                            item_lines, key_line, load_yaml, parse_class_list,
                                            read_text, unique_names)
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
from loop_core.io import atomic_open, atomic_write_text

FORMAT_NAME = "loop-native"
FORMAT_VERSION = 1
META_FILE = "dataset.yaml"


def labels_path(scene_name: str) -> str:
    """Relative path of a scene's label file."""
    return f"scenes/{scene_name}/labels.jsonl"


def image_path(scene_name: str, index: int, ext: str = "jpg") -> str:
    """Relative path of frame ``index`` of a scene."""
    return f"scenes/{scene_name}/images/{index:06d}.{ext}"


# -- writing ---------------------------------------------------------------------------------

def frame_record(frame: Frame, classes: list[ClassInfo]) -> dict:
    return {
        "image": frame.image,
        "width": int(frame.width),
        "height": int(frame.height),
        "instances": [
            {"class": classes[int(c)].name, "obb": [float(v) for v in obb],
             "visibility": round(float(vis), 6)}
            for obb, c, vis in zip(frame.obb, frame.cls, frame.visibility)
        ],
    }


def write_scene(root: str | Path, scene: Scene, classes: list[ClassInfo]) -> Path:
    """Write ``scenes/<scene>/labels.jsonl`` under ``root`` atomically; returns its path.

    The scene is checked first (finite boxes of positive size, known classes, visibility in
    ``[0, 1]``): a bad scene raises ``ValueError`` and the file on disk stays as it was.
    """
    check_scene(scene, len(classes))
    path = Path(root) / labels_path(scene.name)
    with atomic_open(path, "w") as fh:
        for frame in scene.frames:
            fh.write(json.dumps(frame_record(frame, classes)) + "\n")
    return path


def meta_text(dataset: Dataset) -> str:
    """The text of ``dataset.yaml`` for ``dataset``."""
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "name": dataset.name,
        "classes": [
            {"name": c.name, "ratio": float(c.ratio), "symmetry": int(c.symmetry),
             "textured": bool(c.textured)}
            for c in dataset.classes
        ],
        "scenes": [
            {"name": s.name, "labels": labels_path(s.name), "meta": dict(s.meta)}
            for s in dataset.scenes
        ],
    }
    return yaml.safe_dump(meta, sort_keys=False, default_flow_style=None)


def scene_text(scene: Scene, classes: list[ClassInfo]) -> str:
    """The text of a scene's ``labels.jsonl`` (one JSON object per frame)."""
    return "".join(json.dumps(frame_record(f, classes)) + "\n" for f in scene.frames)


def write_meta(dataset: Dataset, root: str | Path | None = None) -> Path:
    """Write ``dataset.yaml`` (class table and scene list) atomically."""
    root = Path(dataset.root if root is None else root)
    path = root / META_FILE
    atomic_write_text(path, meta_text(dataset))
    return path


def _check_scene_names(dataset: Dataset) -> None:
    names = [s.name for s in dataset.scenes]
    for n in names:
        if not n or "/" in n or "\\" in n or n in (".", ".."):
            raise ValueError(f"scene name {n!r} cannot be a folder name")
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate scene names: {names}")


def write_dataset(dataset: Dataset, root: str | Path | None = None) -> Path:
    """Write every scene's labels, then ``dataset.yaml`` (images must already be in place).

    Everything is checked and formatted in memory before the first file is replaced, so a bad
    dataset leaves the folder untouched; each file is then replaced atomically.
    """
    root = Path(dataset.root if root is None else root)
    check_writable(dataset)
    _check_scene_names(dataset)
    plan = WritePlan(root)
    for scene in dataset.scenes:
        plan.text(root / labels_path(scene.name), scene_text(scene, dataset.classes))
    plan.meta(root / META_FILE, meta_text(dataset))
    plan.commit("writing native labels")
    return root / META_FILE


def write(dataset: Dataset, path: str | Path, copy_images: bool = True) -> Path:
    """Write ``dataset`` as a native folder at ``path`` (the ``CORE_FORMATS`` entry point).

    When ``path`` is not the dataset's own root and ``copy_images`` is true, images are copied
    to ``scenes/<scene>/images/<file>`` and the labels point at the copies; otherwise the labels
    keep the image paths as they are (relative to ``path``). Returns the ``dataset.yaml`` path.
    """
    root = Path(path)
    check_writable(dataset)
    _check_scene_names(dataset)
    same_root = root.resolve() == Path(dataset.root).resolve()
    if same_root or not copy_images:
        return write_dataset(dataset, root)
    plan = WritePlan(root)
    scenes = []
    for s in dataset.scenes:
        plan.mkdir(root / "scenes" / s.name / "images")
        frames = []
        for f, name in zip(s.frames, unique_names(s.frames)):
            rel = f"scenes/{s.name}/images/{name}"
            plan.copy(root / rel, dataset.image_path(f))
            frames.append(Frame(rel, f.width, f.height, f.obb, f.cls, f.visibility))
        scenes.append(Scene(s.name, frames, dict(s.meta)))
    copy = Dataset(dataset.classes, scenes, root, dataset.name)
    for scene in copy.scenes:
        plan.text(root / labels_path(scene.name), scene_text(scene, copy.classes))
    plan.meta(root / META_FILE, meta_text(copy))
    plan.commit("writing native dataset")
    return root / META_FILE


# -- reading ---------------------------------------------------------------------------------

def _read_classes(path: Path, meta: dict, node=None) -> list[ClassInfo]:
    if "classes" not in meta:
        raise FormatError(path, None, "no 'classes' list", "add a class table (see README)")
    return parse_class_list(meta.get("classes"), path, item_lines(node, "classes"))


def parse_frame_line(path: Path, lineno: int, line: str, index: dict[str, int],
                     root: Path, check_images: bool) -> Frame:
    """One ``labels.jsonl`` line -> :class:`Frame`; any problem is a :class:`FormatError`."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError as exc:
        raise FormatError(path, lineno, f"not valid JSON ({exc.msg} at column {exc.colno})",
                          "each line must be one complete JSON object; the file may be truncated") from None
    if not isinstance(rec, dict) or not isinstance(rec.get("image"), str) or not rec["image"]:
        raise FormatError(path, lineno, "a frame record needs an 'image' key (a path string)",
                          'write {"image": "scenes/<scene>/images/000000.jpg", ...}')
    check_relative(rec["image"], path, lineno)
    if "width" not in rec or "height" not in rec:
        raise FormatError(path, lineno, "missing 'width'/'height'", "give the image size in pixels")
    width = check_integer(rec["width"], path, lineno, "'width'")
    height = check_integer(rec["height"], path, lineno, "'height'")
    if width <= 0 or height <= 0:
        raise FormatError(path, lineno, f"image size {width}x{height} is not positive",
                          "give the image size in pixels")
    check_image_pixels(path, width, height, lineno)
    if check_images:
        image = root / rec["image"]
        if not image.is_file():
            raise FormatError(path, lineno, f"image {rec['image']!r} does not exist under {root}",
                              "restore the image or remove its line")
        size = image_size(image)
        if size is None:
            raise FormatError(path, lineno, f"image {rec['image']!r} is not a readable image "
                              "(empty, truncated or not an image file)",
                              "restore the image or remove its line")
        if size != (width, height):
            raise FormatError(path, lineno, f"the line says {width}x{height} but image "
                              f"{rec['image']!r} is {size[0]}x{size[1]}",
                              "fix width/height, or relabel the resized image")
    instances = rec.get("instances", [])
    if not isinstance(instances, list):
        raise FormatError(path, lineno, "'instances' must be a list", 'write "instances": [...]')
    obbs, cls, vis = [], [], []
    for j, inst in enumerate(instances):
        if not isinstance(inst, dict):
            raise FormatError(path, lineno, f"instance {j} is not a JSON object",
                              'write {"class": name, "obb": [cx, cy, w, h, theta]}')
        name = inst.get("class")
        if name not in index:
            raise FormatError(path, lineno, f"instance {j}: unknown class {name!r}",
                              f"use one of: {', '.join(index)}")
        obb = inst.get("obb")
        if not (isinstance(obb, list) and len(obb) == 5):
            raise FormatError(path, lineno, f"instance {j}: 'obb' must be [cx, cy, w, h, theta]")
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in obb):
            raise FormatError(path, lineno, f"instance {j}: 'obb' has a non-number {obb}",
                              "write five plain numbers [cx, cy, w, h, theta]")
        obb = [float(v) for v in obb]
        if not all(math.isfinite(v) for v in obb):
            raise FormatError(path, lineno, f"instance {j}: 'obb' has NaN or infinity",
                              "fix or delete the instance")
        if obb[2] <= 0 or obb[3] <= 0:
            raise FormatError(path, lineno, f"instance {j}: box size must be positive, got "
                              f"w={obb[2]}, h={obb[3]}", "fix or delete the instance")
        v = inst.get("visibility", 1.0)
        v = float("nan") if isinstance(v, bool) or not isinstance(v, (int, float)) else float(v)
        if not 0.0 <= v <= 1.0:
            raise FormatError(path, lineno, f"instance {j}: visibility must be a number in [0, 1]",
                              "write the fraction of the part inside the image")
        obbs.append(obb)
        cls.append(index[name])
        vis.append(v)
    return Frame(rec["image"], width, height, np.array(obbs).reshape(-1, 5), np.array(cls, int),
                 np.array(vis))


def read_scene_labels(root: Path, rel: str, classes: list[ClassInfo],
                      check_images: bool = True) -> list[Frame]:
    path = root / rel
    if not path.is_file():
        raise FormatError(path, None, "label file does not exist",
                          f"restore it or remove its scene from {root / META_FILE}")
    index = {c.name: i for i, c in enumerate(classes)}
    frames, lines = [], []
    for lineno, line in enumerate(read_text(path).split("\n"), start=1):
        if line.strip():
            frames.append(parse_frame_line(path, lineno, line, index, root, check_images))
            lines.append(lineno)
    check_unique_images(((f.image, path, n) for f, n in zip(frames, lines)), root)
    return frames


def read_dataset(root: str | Path, check_images: bool = True) -> Dataset:
    """Read a native dataset folder (``dataset.yaml`` + label files) into a :class:`Dataset`."""
    root = Path(root)
    path = root / META_FILE
    if not path.is_file():
        raise FormatError(path, None, "no dataset.yaml here",
                          "point at a LOOP dataset folder, or create one with `loop synth` / `loop label`")
    meta, node = load_yaml(path)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise FormatError(path, key_line(node, "format"), f"format is {got!r}, expected {FORMAT_NAME!r}",
                          f"a native dataset.yaml starts with `format: {FORMAT_NAME}`")
    classes = _read_classes(path, meta, node)
    entries = meta.get("scenes") or []
    lines = item_lines(node, "scenes")
    if not isinstance(entries, list):
        raise FormatError(path, key_line(node, "scenes"), "'scenes' must be a list",
                          "write scenes: [{name: wood_00, labels: scenes/wood_00/labels.jsonl}]")
    scenes, seen = [], set()
    for i, entry in enumerate(entries):
        line = lines[i] if i < len(lines) else None
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            raise FormatError(path, line, f"scene entry {i} needs a 'name'",
                              "write {name: wood_00, labels: scenes/wood_00/labels.jsonl}")
        name = check_folder_name(entry["name"], path, line)
        if name in seen:
            raise FormatError(path, line, f"scene {name!r} is listed twice", "give scenes unique names")
        seen.add(name)
        meta_i = entry.get("meta") or {}
        if not isinstance(meta_i, dict):
            raise FormatError(path, line, f"scene {name!r}: 'meta' must be a mapping")
        rel = check_relative(entry.get("labels", labels_path(name)), path, line, "labels")
        frames = read_scene_labels(root, rel, classes, check_images)
        scenes.append(Scene(name, frames, dict(meta_i)))
    check_unique_images(((f.image, root / labels_path(s.name), None)
                         for s in scenes for f in s.frames), root)
    return Dataset(classes, scenes, root, str(meta.get("name", root.name)))


def remap_classes(dataset: Dataset, classes) -> Dataset:
    """``dataset`` with its instances re-indexed into another class table (matched by name).

    :param classes: anything ``classes=`` accepts (see ``loop_core.data.formats._common``); names
        alone keep the dataset's own ratios/symmetry for those names.
    :raises FormatError: when an instance's class is not in the new table.
    """
    from loop_core.data.formats._common import coerce_classes

    own = {c.name: c for c in dataset.classes}
    given = coerce_classes(classes)
    table = [c if isinstance(c, ClassInfo) else own.get(c, ClassInfo(c, 1.0)) for c in given]
    index = {c.name: i for i, c in enumerate(table)}
    lut = np.array([index.get(n, -1) for n in dataset.class_names], dtype=np.int64)
    scenes = []
    for s in dataset.scenes:
        frames = []
        for f in s.frames:
            new = lut[f.cls] if len(f) else f.cls
            if (new < 0).any():
                missing = dataset.class_names[int(f.cls[np.flatnonzero(new < 0)[0]])]
                raise FormatError(dataset.root / labels_path(s.name), None,
                                  f"class {missing!r} (frame {f.image}) is not in the given class table",
                                  f"add it to classes=, which has: {', '.join(index)}")
            frames.append(Frame(f.image, f.width, f.height, f.obb, new, f.visibility))
        scenes.append(Scene(s.name, frames, dict(s.meta)))
    return Dataset(table, scenes, dataset.root, dataset.name)


def read(path: str | Path, classes=None, check_images: bool = True) -> Dataset:
    """Read a native dataset: its folder, its ``dataset.yaml`` or one scene's ``labels.jsonl``.

    A ``labels.jsonl`` path reads the whole dataset's class table and keeps only that scene.
    ``classes`` re-indexes the instances into another class table, by name (:func:`remap_classes`).
    """
    path = Path(path)
    scene = None
    if path.is_file() and path.name == META_FILE:
        path = path.parent
    elif path.is_file() and path.suffix == ".jsonl":
        root = path.parent.parent.parent  # <root>/scenes/<scene>/labels.jsonl
        if not (root / META_FILE).is_file():
            raise FormatError(path, None, f"no {META_FILE} two folders up, so the classes are unknown",
                              "keep labels.jsonl inside its dataset folder (scenes/<scene>/)")
        path, scene = root, path.parent.name
    dataset = read_dataset(path, check_images)
    if scene is not None:
        dataset = dataset.subset([scene])
    return dataset if classes is None else remap_classes(dataset, classes)
