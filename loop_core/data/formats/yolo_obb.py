"""Ultralytics YOLO-OBB labels (``class x1 y1 x2 y2 x3 y3 x4 y4``, normalised), read and written.

Layout (what LOOP writes; Ultralytics trains on it as is)::

    data.yaml                   train: [images/wood_00, ...]  val: [...]  names: {0: glue, ...}
    images/<scene>/000000.jpg
    labels/<scene>/000000.txt   one box per line; no file (or an empty one) = no objects
    loop.yaml                   LOOP's sidecar (class table, scene meta); optional

Each image folder listed under ``train``/``val``/``test`` is a scene (its labels are the same
path with the last ``images`` component replaced by ``labels``, Ultralytics' rule); without those
keys, every sub-folder of ``images/`` is one. Folders are resolved against ``path:`` when it names
an existing folder, otherwise against the ``data.yaml`` folder (LOOP writes no ``path:``, so
Ultralytics too resolves them against the ``data.yaml`` folder and the export can be moved).

Corners are divided by the image width/height. Ultralytics drops a label file with a value
outside ``[0, 1]`` as corrupt, so a part that crosses the image border is written clipped to the
image (:func:`clipped_corners`: its visible part, not the whole part; docs/formats.md says what
is lost) and a part with under 1 px^2 inside is left out. Ultralytics itself has no heading:
it refits every box with ``minAreaRect`` and keeps an angle in ``[0, pi/2)``. LOOP writes the
corners in its own order ``p0..p3`` (first edge = heading) and reads the first edge back as the
heading, so the heading survives a round trip through LOOP's own reader, not through Ultralytics.
Visibility is not representable (1.0 on read; the sidecar does not keep it per box).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from loop_core.data.errors import FormatError
from loop_core.data.formats._common import (IMAGE_EXTENSIONS, SIDECAR_FILE, RawFrame, RawScene,
                                            WritePlan, check_boxes, check_writable, coerce_classes,
                                            find_image, finish, fmt, image_size, key_line,
                                            load_yaml, names_from_mapping, parse_floats,
                                            read_sidecar, read_text, relpath, sidecar_text,
                                            unique_names)
from loop_core.data.model import Dataset
from loop_core.geometry import corners_to_obb, obb_to_corners

NAME = "yolo_obb"
DATA_YAML = "data.yaml"
SPLIT_KEYS = ("train", "val", "test")
# Normalised coordinates far outside [0, 1] mean pixel coordinates were written by mistake.
_NORMALISED_RANGE = (-1.0, 2.0)


def labels_dir(images: Path) -> Path:
    """Ultralytics' rule: the last ``images`` component of the path becomes ``labels``."""
    parts = list(images.parts)
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            return Path(*parts)
    raise ValueError(f"{images} has no 'images' component, so its labels folder is unknown")


def parse_label_file(path: Path, width: int, height: int, id_to_name: list[str] | None
                     ) -> tuple[list[str], np.ndarray, list[int]]:
    """One label file -> ``(names, obb (N,5) pixels, lines)``; ids index ``id_to_name``."""
    text = read_text(path)
    names, corners, lines = [], [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 9:
            hint = (" (5 fields is the axis-aligned `class cx cy w h` detect format)"
                    if len(tokens) == 5 else "")
            raise FormatError(path, lineno, f"expected `class x1 y1 x2 y2 x3 y3 x4 y4` (9 fields), "
                              f"got {len(tokens)}{hint}", "fix or delete the line; the file may be truncated")
        try:
            cid = int(tokens[0])
        except ValueError:
            raise FormatError(path, lineno, f"class {tokens[0]!r} is not an integer id",
                              "the first field is the class index of data.yaml's names") from None
        if id_to_name is not None and not 0 <= cid < len(id_to_name):
            raise FormatError(path, lineno, f"unknown class id {cid}",
                              f"use an id in 0..{len(id_to_name) - 1} (data.yaml names)")
        xy = parse_floats(tokens[1:], path, lineno, "corner")
        lo, hi = _NORMALISED_RANGE
        if min(xy) < lo or max(xy) > hi:
            raise FormatError(path, lineno, f"coordinates {xy} are not normalised to [0, 1]",
                              "divide x by the image width and y by its height")
        corners.append(xy)
        names.append(id_to_name[cid] if id_to_name is not None else str(cid))
        lines.append(lineno)
    c = np.array(corners, dtype=np.float64).reshape(-1, 4, 2) * np.array([width, height], float)
    obb = corners_to_obb(c).reshape(-1, 5)
    check_boxes(obb, path, lines)
    return names, obb, lines


def _read_names(yaml_path: Path | None, classes, root: Path) -> tuple[list[str], dict, object]:
    """``(id -> name, data.yaml mapping, its YAML node)`` (from ``classes`` when no data.yaml)."""
    if yaml_path is None:
        given = coerce_classes(classes)
        if given is None:
            raise FormatError(root / DATA_YAML, None, "no data.yaml, so the class ids have no names",
                              "put data.yaml (names: {0: name}) beside images/ and labels/, or pass classes=")
        return [c if isinstance(c, str) else c.name for c in given], {}, None
    data, node = load_yaml(yaml_path)
    if not isinstance(data, dict) or "names" not in data:
        raise FormatError(yaml_path, None, "no 'names:' key", "add names: {0: name, 1: other}")
    return names_from_mapping(data["names"], yaml_path, key_line(node, "names")), data, node


def _find_yaml(start: Path, levels: int = 3) -> Path | None:
    d = start
    for _ in range(levels + 1):
        if (d / DATA_YAML).is_file():
            return d / DATA_YAML
        d = d.parent
    return None


def _image_dirs(yaml_path: Path | None, data: dict, node, root: Path) -> list[tuple[Path, str]]:
    base = root
    if data.get("path"):
        p = Path(str(data["path"]))
        p = p if p.is_absolute() else root / p
        base = p if p.is_dir() else root
    dirs: list[tuple[Path, str]] = []
    for key in SPLIT_KEYS:
        entries = data.get(key)
        if entries in (None, ""):
            continue
        for e in entries if isinstance(entries, list) else [entries]:
            d = base / str(e)
            if d.suffix == ".txt":
                raise FormatError(yaml_path, key_line(node, key), f"{key}: {e} is an image list file",
                                  "list image folders (images/<name>) instead of .txt lists")
            if not d.is_dir():
                raise FormatError(yaml_path, key_line(node, key), f"{key}: folder {d} does not exist",
                                  "fix the folder or remove it from the list")
            if all(d.resolve() != seen.resolve() for seen, _ in dirs):
                dirs.append((d, key))
    if not dirs:
        images = root / "images"
        if not images.is_dir():
            raise FormatError(yaml_path or root, None, "no train/val/test folders and no images/",
                              "list image folders under train:/val: in data.yaml")
        subs = sorted(d for d in images.iterdir() if d.is_dir())
        dirs = [(d, "train") for d in subs] or [(images, "train")]
    return dirs


def _read_scene(images: Path, split: str, root: Path, id_to_name: list[str]) -> RawScene:
    try:
        labels = labels_dir(images)
    except ValueError as exc:
        raise FormatError(images, None, str(exc), "keep images under .../images/... and labels "
                          "under .../labels/...") from None
    name = images.name if images.resolve() != (root / "images").resolve() else root.name
    scene = RawScene(name, meta={"split": split})
    files = sorted(p for p in images.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    stems = {p.stem for p in files}
    if len(stems) != len(files):
        dup = sorted(p.name for p in files if sum(q.stem == p.stem for q in files) > 1)
        raise FormatError(images, None, f"images {dup} share a name, so one label file would "
                          "label them all", "keep one image per name")
    if labels.is_dir():
        for orphan in sorted(labels.glob("*.txt")):
            if orphan.stem not in stems:
                raise FormatError(orphan, None, f"no image {orphan.stem}.* in {images}",
                                  "restore the image or delete this label file")
    for img in files:
        scene.frames.append(_read_frame(img, labels / f"{img.stem}.txt", root, id_to_name))
    return scene


def _read_frame(img: Path, label: Path, root: Path, id_to_name: list[str]) -> RawFrame:
    size = image_size(img)
    if size is None:
        raise FormatError(label if label.is_file() else img, None, f"image {img} cannot be read",
                          "restore the image")
    names, obb, lines = (parse_label_file(label, size[0], size[1], id_to_name)
                         if label.is_file() else ([], np.zeros((0, 5)), []))
    return RawFrame(relpath(img, root), size[0], size[1], label, names, obb,
                    np.ones(len(names)), lines)


def read(path, classes=None) -> Dataset:
    """Read a YOLO-OBB dataset (its folder or ``data.yaml``), or one label file (one frame).

    :param classes: class table override; ids still go through ``data.yaml`` names when there is
        one, then map to ``classes`` by name. Without ``data.yaml``, ids index ``classes``.
    """
    path = Path(path)
    if path.is_file() and path.suffix == ".txt":
        yaml_path = _find_yaml(path.parent)
        root = yaml_path.parent if yaml_path else path.parent.parent
        id_to_name, _, _ = _read_names(yaml_path, classes, root)
        try:
            images = _images_dir_of(path.parent)
        except ValueError as exc:
            raise FormatError(path, None, str(exc)) from None
        img = find_image(images, path.stem)
        if img is None:
            raise FormatError(path, None, f"no image {path.stem}.* in {images}",
                              "restore the image or delete this label file")
        raws = [RawScene(images.name, [_read_frame(img, path, root, id_to_name)])]
    else:
        if path.is_file():
            yaml_path, root = path, path.parent
        elif path.is_dir():
            root = path
            yaml_path = root / DATA_YAML if (root / DATA_YAML).is_file() else None
        else:
            raise FormatError(path, None, "no such file or folder", "check the path")
        id_to_name, data, node = _read_names(yaml_path, classes, root)
        raws = [_read_scene(d, split, root, id_to_name)
                for d, split in _image_dirs(yaml_path, data, node, root)]
        names = [r.name for r in raws]
        if len(set(names)) != len(names):
            raise FormatError(yaml_path or root, None, f"image folders share a name: {names}",
                              "give every image folder its own name (it becomes the scene name)")
    return finish(raws, root, root.name, classes, id_to_name, read_sidecar(root))


def _images_dir_of(labels: Path) -> Path:
    parts = list(labels.parts)
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] == "labels":
            parts[i] = "images"
            return Path(*parts)
    raise ValueError(f"{labels} has no 'labels' component, so its images folder is unknown")


#: A box with less than this many square pixels inside the image is not written.
MIN_CLIPPED_AREA = 1.0


def clip_polygon(poly: np.ndarray, width: float, height: float) -> np.ndarray:
    """The part of a convex polygon ``(K, 2)`` inside ``[0, width] x [0, height]``
    (Sutherland-Hodgman against the four image edges; the vertex order is kept)."""
    out = np.asarray(poly, dtype=np.float64)
    for axis, limit, keep_below in ((0, 0.0, False), (0, width, True), (1, 0.0, False),
                                    (1, height, True)):
        if len(out) == 0:
            break
        d = out[:, axis] - limit
        inside = d <= 0 if keep_below else d >= 0
        pts = []
        for i in range(len(out)):
            j = (i + 1) % len(out)
            if inside[i]:
                pts.append(out[i])
            if inside[i] != inside[j]:
                t = d[i] / (d[i] - d[j])
                pts.append(out[i] + t * (out[j] - out[i]))
        out = np.array(pts).reshape(-1, 2)
    return out


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def clipped_corners(obb: np.ndarray, width: int, height: int) -> np.ndarray | None:
    """Four points inside the image for one box, or ``None`` when too little of it is inside.

    A box inside the image keeps its corners. A box that crosses the border is clipped to the
    image (polygon clipping, up to 8 vertices), reduced to its 4 vertices of largest area (a
    triangle gets the midpoint of its longest edge), and started at the edge closest to the
    heading, so the first edge still points along the part.
    """
    corners = obb_to_corners(obb)[0]
    if ((corners >= 0) & (corners <= [width, height])).all():
        return corners
    poly = clip_polygon(corners, width, height)
    if len(poly) < 3 or _area(poly) < MIN_CLIPPED_AREA:
        return None
    if len(poly) == 3:
        k = int(np.argmax(np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)))
        poly = np.insert(poly, k + 1, 0.5 * (poly[k] + poly[(k + 1) % 3]), axis=0)
    elif len(poly) > 4:
        from itertools import combinations

        best = max(combinations(range(len(poly)), 4), key=lambda ix: _area(poly[list(ix)]))
        poly = poly[list(best)]
    heading = np.array([np.cos(obb[4]), np.sin(obb[4])])
    edges = np.roll(poly, -1, axis=0) - poly
    k = int(np.argmax(edges @ heading / np.maximum(np.linalg.norm(edges, axis=1), 1e-12)))
    return np.roll(poly, -k, axis=0)


def label_text(frame) -> str:
    """The label file of one frame: corners in LOOP's order, normalised by the image size.

    Every value is in ``[0, 1]``, Ultralytics' rule (its label check drops a file with one value
    outside): a box crossing the border is clipped to the image (:func:`clipped_corners`); one
    with less than ``MIN_CLIPPED_AREA`` inside is left out.
    """
    size = np.array([frame.width, frame.height], float)
    rows = []
    for c, box in zip(frame.cls, frame.obb):
        corners = clipped_corners(box, frame.width, frame.height)
        if corners is None:
            continue
        xy = np.clip(corners / size, 0.0, 1.0)  # only float rounding: corners are inside
        rows.append(" ".join([str(int(c))] + [fmt(v) for v in xy.reshape(-1)]))
    return "".join(r + "\n" for r in rows)


def write(dataset: Dataset, path, copy_images: bool = True) -> Path:
    """Write ``dataset`` as YOLO-OBB under ``path`` (layout in the module docstring).

    Scenes whose ``meta["split"]`` is ``train`` (or unset) are listed under ``train``, the
    others under ``val``; with no other scene, ``val`` repeats ``train`` (Ultralytics needs one).
    """
    root = Path(path)
    check_writable(dataset)
    plan = WritePlan(root)
    train, val = [], []
    for s in dataset.scenes:
        plan.mkdir(root / "images" / s.name)
        plan.mkdir(root / "labels" / s.name)
        (train if s.meta.get("split", "train") == "train" else val).append(f"images/{s.name}")
        for f, name in zip(s.frames, unique_names(s.frames)):
            if copy_images:
                plan.copy(root / "images" / s.name / name, dataset.image_path(f))
            plan.text(root / "labels" / s.name / f"{Path(name).stem}.txt", label_text(f))
    data = {"train": train, "val": val or train, "nc": dataset.num_classes,
            "names": {i: n for i, n in enumerate(dataset.class_names)}}
    header = ("# Ultralytics YOLO-OBB dataset written by LOOP. Folders are relative to this file\n"
              "# (no `path:` key). Labels: `class x1 y1 .. x4 y4` normalised, first edge = heading.\n")
    plan.meta(root / DATA_YAML, header + yaml.safe_dump(data, sort_keys=False))
    plan.meta(root / SIDECAR_FILE, sidecar_text(dataset))
    plan.commit(f"writing {NAME}")
    return root
