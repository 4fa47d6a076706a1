"""The hand-made labels of frame 0: read them in any supported format and pick each video's.

``first=`` of ``loop label`` is a labelled dataset in any format the core reads (native, original
LOOP, DOTA, CVAT XML, ... through ``loop_core.data.formats.load_labels`` when present, else the
native format). Each video takes the labelled frame of the scene with the same name, or the frame
whose image file has the video's name; a dataset with a single labelled frame serves a single
video whatever the names.

Several exports, one per video (CVAT exports one XML per task, and a task is one video): a
folder holding several ``<video>.xml`` files, or one sub-folder per video (``<video>/``, e.g. an
unzipped CVAT export with its ``annotations.xml``), is read export by export; each export's
labelled frame serves the video named like the export. Their class tables are merged by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from loop_core.data.model import Dataset, Frame


@dataclass(frozen=True)
class FirstLabels:
    """Frame-0 labels of one video: ``obb (N, 5)``, ``cls (N,)`` and the frame's size."""

    obb: np.ndarray
    cls: np.ndarray
    width: int
    height: int
    source: str


def load_dataset(path: str | Path, format: str | None = None, classes=None) -> Dataset:
    """Read ``path`` with the core's sniffing reader when it exists, else as native."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: first-frame labels not found (fix: first=PATH to a "
                                "labelled dataset, e.g. a native dataset folder)")
    try:
        from loop_core.data.formats import load_labels  # the sniffing reader (formats issue)
    except ImportError:
        load_labels = None
    if load_labels is not None:
        exports = find_exports(path)
        if exports:
            return merge_exports(path, exports, format, classes)
        return load_labels(str(path), format=format, classes=classes, check_images=False)
    if format not in (None, "native"):
        raise ValueError(f"format {format!r} is not readable in this build; only 'native' is "
                         "(fix: convert the labels, or omit first_format)")
    from loop_core.data.formats import native

    root = path.parent if path.is_file() and path.name == native.META_FILE else path
    return native.read_dataset(root, check_images=False)


def _sniff(path: Path) -> str | None:
    from loop_core.data.formats import FormatError, sniff_format

    try:
        return sniff_format(path)
    except (FormatError, OSError):
        return None


def find_exports(path: Path) -> list[tuple[str, Path]]:
    """``[(video name, export path)]`` when ``path`` is a folder of exports, one per video:
    ``<video>.xml`` files and ``<video>/`` sub-folders that each hold labels (two or more in all,
    or sub-folders in a folder that is no labelled dataset itself); ``[]`` otherwise."""
    path = Path(path)
    if not path.is_dir():
        return []
    xmls = [(p.stem, p) for p in sorted(path.glob("*.xml")) if p.is_file()]
    folders = [(d.name, d) for d in sorted(path.iterdir()) if d.is_dir() and _sniff(d)]
    if len(xmls) >= 2:
        return xmls + folders
    top = _sniff(path)
    if top is None or (top == "cvat" and xmls and folders):
        return xmls + folders
    return []


def merge_exports(root: Path, exports: list[tuple[str, Path]], format: str | None = None,
                  classes=None) -> Dataset:
    """One dataset from several exports (see the module docstring): an export holding one scene
    gives it the export's name; the class tables are merged by name, in order of appearance
    (``classes=``, or a ``loop.yaml`` in ``root``, is the table of every export when given)."""
    from loop_core.data.formats import load_labels
    from loop_core.kit.formats import SIDECAR_FILE
    from loop_core.data.model import ClassInfo, Scene

    root = Path(root)
    if classes is None and (root / SIDECAR_FILE).is_file():
        classes = str(root / SIDECAR_FILE)
    table: dict[str, ClassInfo] = {}
    ratios: dict[str, list[float]] = {}
    read = []
    for name, export in exports:
        ds = load_labels(str(export), format=format, classes=classes, check_images=False)
        read.append((name, export, ds))
        for c in ds.classes:
            known = table.setdefault(c.name, c)
            if (known.symmetry, known.textured) != (c.symmetry, c.textured):
                raise ValueError(
                    f"{export}: class {c.name!r} has symmetry {c.symmetry}, textured {c.textured} "
                    f"but an earlier export says symmetry {known.symmetry}, textured "
                    f"{known.textured} (fix: one class table for every export: classes=loop.yaml)")
        for _, f in ds.frames():
            for box, k in zip(f.obb, f.cls):
                ratios.setdefault(ds.classes[k].name, []).append(box[2] / box[3])
    for n, c in list(table.items()):
        # exports that each derived the ratio from their own boxes: the median over all of them
        differ = {d.classes[i].ratio for _, _, d in read for i in range(d.num_classes)
                  if d.classes[i].name == n}
        if len(differ) > 1 and ratios.get(n):
            table[n] = ClassInfo(n, float(np.median(ratios[n])), c.symmetry, c.textured)
    index = {n: i for i, n in enumerate(table)}
    scenes, seen = [], {}
    for name, export, ds in read:
        base = export.relative_to(root).parent if export.is_file() else export.relative_to(root)
        remap = np.array([index[c.name] for c in ds.classes], dtype=np.int64)
        for s in ds.scenes:
            scene_name = name if len(ds.scenes) == 1 else s.name
            if scene_name in seen:
                raise ValueError(f"{export} and {seen[scene_name]} both label a video called "
                                 f"{scene_name!r} (fix: one export per video, named after it)")
            seen[scene_name] = export
            frames = [Frame((base / f.image).as_posix(), f.width, f.height, f.obb,
                            remap[f.cls], f.visibility) for f in s.frames]
            scenes.append(Scene(scene_name, frames, dict(s.meta)))
    return Dataset(list(table.values()), scenes, root, root.name)


def _labelled_frame(frames: list[Frame]) -> Frame | None:
    return next((f for f in frames if len(f)), frames[0] if frames else None)


def pick(dataset: Dataset, video_names: list[str]) -> dict[str, FirstLabels]:
    """Frame-0 labels for each video name; unmatched names are an error listing the choices."""
    by_scene = {s.name: _labelled_frame(s.frames) for s in dataset.scenes}
    by_image = {Path(f.image).stem: f for s in dataset.scenes for f in s.frames if len(f)}
    labelled = [f for s in dataset.scenes for f in s.frames if len(f)]
    out, missing = {}, []
    for name in video_names:
        frame = by_scene.get(name) or by_image.get(name)
        if frame is None and len(video_names) == 1 and len(labelled) == 1:
            frame = labelled[0]
        if frame is None:
            missing.append(name)
            continue
        out[name] = FirstLabels(frame.obb.copy(), frame.cls.copy(), frame.width, frame.height,
                                frame.image)
    if missing:
        raise ValueError(
            f"no first-frame labels for video(s) {missing}; the labels hold scenes "
            f"{sorted(by_scene)} and labelled images {sorted(by_image)[:20]} (fix: name each "
            "scene, or the labelled image, after its video; or give one export per video, named "
            "after it: first=labels/ holding <video>.xml or <video>/ for each video)")
    return out


def textured_flags_known(path: str | Path, format: str | None = None, classes=None) -> bool:
    """Whether the labels at ``path`` (or ``classes=``) say which parts are textured: a native
    dataset, a class table with rows (``classes=loop.yaml``, a ``dataset.yaml``) or a ``loop.yaml``
    beside the export do; CVAT, YOLO, DOTA and the original LOOP format alone only name them."""
    from loop_core.data.formats import sniff_format
    from loop_core.kit.formats import SIDECAR_FILE, coerce_classes
    from loop_core.data.model import ClassInfo

    if classes is not None:
        try:
            return all(isinstance(c, ClassInfo) for c in coerce_classes(classes))
        except (TypeError, ValueError, OSError):
            return False
    path = Path(path)
    if path.is_dir() and (path / SIDECAR_FILE).is_file():
        return True
    for _, export in find_exports(path) or [("", path)]:
        try:
            fmt = format or sniff_format(export)
        except Exception:  # noqa: BLE001 - an unreadable export has already failed to load
            return False
        folder = export if export.is_dir() else export.parent
        if fmt != "native" and not (folder / SIDECAR_FILE).is_file():
            return False
    return True


def class_table_warnings(path: str | Path, dataset: Dataset, format: str | None = None,
                         classes=None) -> list[str]:
    """Warnings about the class table the first-frame labels gave (printed by ``loop label``):
    every class untextured because the format only names them (the tables' Textured group
    would stay empty without a word)."""
    if any(c.textured for c in dataset.classes) or textured_flags_known(path, format, classes):
        return []
    names = ", ".join(c.name for c in dataset.classes)
    return [f"class table: the labels name the parts ({names}) but do not say which carry print, "
            "so every part is marked untextured and the Textured group of the evaluation tables "
            "stays empty. If some parts are textured, pass a class table: classes=loop.yaml with "
            "rows {name, ratio, symmetry, textured} (or put that loop.yaml beside the labels; "
            "docs/formats.md, 'The class table of a foreign format')"]
