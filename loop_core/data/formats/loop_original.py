"""The original LOOP dataset format (github m4nh/Loop, 2018), read and written for its users.

Layout (image paths in the label files are relative to the dataset folder)::

    class_map.txt              JSON {"0": "glue", "1": "clip"}   (ids < 0 are ignored)
    models_ratios.txt          rows `classname w,h`              (ratio = w / h; optional)
    scan_01.txt                one row per image (below)
    scan_01/images/0000000.jpg
    loop.yaml                  LOOP's sidecar (symmetry, textured, scene meta); optional

A row is ``image_path`` then one space-separated token per instance,
``label,p0x,p0y,p1x,p1y,p2x,p2y,p3x,p3y[,score]``: the class id and the four corners in pixels,
``p0 -> p1`` being the part's heading (``loop_core.geometry.corners_to_obb``). The optional score
(prediction files) is ignored. A scene is a label file ``<name>.txt`` whose ``<name>/`` folder
sits beside it (or whose name starts with ``scan_``). The image size is read from the image.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from loop_core.data.errors import FormatError
from loop_core.data.formats._common import (SIDECAR_FILE, RawFrame, RawScene, WritePlan,
                                            check_boxes, check_relative, check_writable, clean_name,
                                            coerce_classes, finish, fmt, image_size, parse_floats,
                                            read_sidecar, read_text, sidecar_text)
from loop_core.data.model import Dataset
from loop_core.geometry import corners_to_obb, obb_to_corners

NAME = "loop_original"
CLASS_MAP = "class_map.txt"
RATIOS = "models_ratios.txt"
_NOT_SCENES = {CLASS_MAP, RATIOS}


def is_scene_file(path: Path) -> bool:
    return (path.suffix == ".txt" and path.name not in _NOT_SCENES
            and (path.name.startswith("scan_") or (path.parent / path.stem).is_dir()))


def _read_class_map(root: Path) -> dict[int, str] | None:
    path = root / CLASS_MAP
    if not path.is_file():
        return None
    try:
        data = json.loads(read_text(path))
    except json.JSONDecodeError as exc:
        raise FormatError(path, exc.lineno, f"not valid JSON ({exc.msg})",
                          'write {"0": "name", "1": "other"}; the file may be truncated') from None
    if not isinstance(data, dict):
        raise FormatError(path, 1, "class map must be a JSON object", 'write {"0": "name"}')
    try:
        ids = {int(k): v for k, v in data.items()}
    except ValueError:
        raise FormatError(path, 1, "class ids must be integers", 'write {"0": "name"}') from None
    valid = sorted((k, clean_name(v)) for k, v in ids.items() if k >= 0)
    names = [v for _, v in valid]
    if not names or not all(names) or len(set(names)) != len(names):
        raise FormatError(path, 1, f"class map names {names} are empty or not unique",
                          'write {"0": "name", "1": "other"} with unique names')
    return dict(valid)


def _read_ratios(root: Path) -> dict[str, float]:
    path = root / RATIOS
    ratios: dict[str, float] = {}
    if not path.is_file():
        return ratios
    for lineno, line in enumerate(read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 2 or len(parts[1].split(",")) != 2:
            raise FormatError(path, lineno, f"expected `classname w,h`, got {line!r}",
                              "write one `classname w,h` per line")
        w, h = parse_floats(parts[1].split(","), path, lineno, "ratio")
        if w <= 0 or h <= 0:
            raise FormatError(path, lineno, f"w and h must be positive, got {w},{h}")
        ratios[parts[0]] = w / h
    return ratios


def _resolve_image(root: Path, scene: str, token: str, path: Path, line: int) -> Path:
    """The image of a row, always under ``root``. The 2018 release wrote absolute paths of the
    machine that made it: such a path is read as ``<root>/<scene>/images/<file name>``."""
    p = Path(token)
    if p.is_absolute() or (len(token) > 1 and token[1] == ":"):
        moved = root / scene / "images" / Path(token.replace("\\", "/")).name
        if moved.is_file():
            return moved
        raise FormatError(path, line, f"image {token!r} is an absolute path and "
                          f"{moved} does not exist", "write the image path relative to the "
                          "dataset folder (scan_XX/images/0000000.jpg), inside it")
    check_relative(token, path, line)
    return root / p


def _read_scene(path: Path, root: Path, id_to_name: dict[int, str]) -> RawScene:
    scene = RawScene(path.stem)
    text = read_text(path)
    for lineno, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        image = _resolve_image(root, scene.name, tokens[0], path, lineno)
        size = image_size(image)
        if size is None:
            raise FormatError(path, lineno, f"image {tokens[0]!r} is missing or unreadable "
                              f"(looked at {image})", "restore the image or delete its row")
        corners, names = [], []
        for j, tok in enumerate(tokens[1:], start=1):
            fields = tok.split(",")
            if len(fields) not in (9, 10):
                raise FormatError(path, lineno, f"instance {j} has {len(fields)} comma-separated "
                                  "fields, expected 9 (label and 4 corners) or 10 (plus score)",
                                  "write label,p0x,p0y,p1x,p1y,p2x,p2y,p3x,p3y; the row may be truncated")
            try:
                label = int(fields[0])
            except ValueError:
                raise FormatError(path, lineno, f"instance {j}: label {fields[0]!r} is not an "
                                  "integer class id", f"use an id of {CLASS_MAP}") from None
            if label not in id_to_name:
                raise FormatError(path, lineno, f"instance {j}: unknown class id {label}",
                                  f"use one of the ids {sorted(id_to_name)} or add it to {CLASS_MAP}")
            corners.append(parse_floats(fields[1:9], path, lineno, f"instance {j}"))
            names.append(id_to_name[label])
        obb = corners_to_obb(np.array(corners).reshape(-1, 4, 2)).reshape(-1, 5)
        lines = [lineno] * len(names)
        check_boxes(obb, path, lines)
        scene.frames.append(RawFrame(_relative(image, root), size[0], size[1], path, names, obb,
                                     np.ones(len(names)), lines))
    return scene


def _relative(image: Path, root: Path) -> str:
    try:
        return image.relative_to(root).as_posix()
    except ValueError:
        return str(image)


def read(path, classes=None) -> Dataset:
    """Read an original-LOOP dataset folder, or one of its ``scan_XX.txt`` files (that scene).

    :param classes: class table override (see ``loop_core.data.formats._common``); needed when
        the folder has no ``class_map.txt`` (ids then index ``classes``).
    """
    path = Path(path)
    if path.is_file() and path.name in _NOT_SCENES:
        path = path.parent
    if path.is_file():
        root, files = path.parent, [path]
    elif path.is_dir():
        root, files = path, sorted(p for p in path.glob("*.txt") if is_scene_file(p))
    else:
        raise FormatError(path, None, "no such file or folder", "check the path")
    sidecar = read_sidecar(root)
    class_map = _read_class_map(root)
    if class_map is None:
        if classes is None:
            raise FormatError(root / CLASS_MAP, None, "class map missing",
                              'write class_map.txt ({"0": "name"}) or pass classes=[...]')
        given = coerce_classes(classes)
        class_map = {i: (c if isinstance(c, str) else c.name) for i, c in enumerate(given)}
    if not files:
        raise FormatError(root, None, "no scan label files (scan_XX.txt beside scan_XX/) here",
                          "point at the folder that holds scan_XX.txt and class_map.txt")
    scenes = [_read_scene(f, root, class_map) for f in files]
    format_names = [class_map[k] for k in sorted(class_map)]
    return finish(scenes, root, root.name, classes, format_names, sidecar, _read_ratios(root))


def write(dataset: Dataset, path, copy_images: bool = True) -> Path:
    """Write ``dataset`` as an original-LOOP folder at ``path`` (atomic per file).

    Images are copied to ``<scene>/images/0000000.<ext>`` (numbered in frame order) unless
    ``copy_images=False``, in which case the rows point at the images where they are.
    Visibility is not representable and is dropped; symmetry, textured flags and scene meta go
    to the sidecar ``loop.yaml``. Returns the folder.
    """
    root = Path(path)
    check_writable(dataset)
    for s in dataset.scenes:
        if not s.name or any(ch.isspace() for ch in s.name) or "/" in s.name:
            raise ValueError(f"scene name {s.name!r} cannot be a LOOP scan name (no spaces or /)")
    names = dataset.class_names
    plan = WritePlan(root)
    for s in dataset.scenes:
        plan.mkdir(root / s.name / "images")
        rows = []
        for i, f in enumerate(s.frames):
            src = dataset.image_path(f)
            if copy_images:
                rel = f"{s.name}/images/{i:07d}{Path(f.image).suffix or '.jpg'}"
                plan.copy(root / rel, src)
            else:
                rel = _relative(src.resolve(), root.resolve())
            if any(ch.isspace() for ch in rel):
                raise ValueError(f"image path {rel!r} contains a space, which this format cannot hold")
            corners = obb_to_corners(f.obb).reshape(-1, 8)
            inst = [",".join([str(int(c))] + [fmt(v) for v in xy]) for c, xy in zip(f.cls, corners)]
            rows.append(" ".join([rel] + inst))
        plan.text(root / f"{s.name}.txt", "".join(r + "\n" for r in rows))
    plan.meta(root / CLASS_MAP, json.dumps({str(i): n for i, n in enumerate(names)}) + "\n")
    plan.meta(root / RATIOS, "".join(f"{c.name} {fmt(c.ratio)},1\n" for c in dataset.classes))
    plan.meta(root / SIDECAR_FILE, sidecar_text(dataset))
    plan.commit(f"writing {NAME}")
    return root
