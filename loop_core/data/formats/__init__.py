"""Dataset formats: each has ``read(path, classes=None) -> Dataset`` and ``write(dataset, path)``.

``CORE_FORMATS`` maps a format name to an object with ``name``, ``read``, ``write`` and
``description``; plugins add more through the hook ``loop_dataset_formats`` (see
``loop_core.plugins.dataset_formats``). :func:`load_labels` reads labels in any of them, telling
the format from the path when it is not given (``loop label first=...`` uses it). The formats
are described, with examples, in ``docs/formats.md``.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from types import SimpleNamespace

from loop_core.data.errors import FormatError
from loop_core.data.formats import cvat, dota, loop_original, native, yolo_obb
from loop_core.data.model import Dataset


def _fmt(name, module, read, write, description):
    return SimpleNamespace(name=name, module=module, read=read, write=write,
                           description=description)


CORE_FORMATS = {
    "native": _fmt("native", native, native.read, native.write,
                   "LOOP's own: dataset.yaml + scenes/<scene>/labels.jsonl"),
    "loop_original": _fmt("loop_original", loop_original, loop_original.read, loop_original.write,
                          "the 2018 LOOP release: scan_XX.txt, class_map.txt, models_ratios.txt"),
    "dota": _fmt("dota", dota, dota.read, dota.write,
                 "DOTA v1 text: labelTxt/<image>.txt, x1 y1 .. x4 y4 class difficult"),
    "yolo_obb": _fmt("yolo_obb", yolo_obb, yolo_obb.read, yolo_obb.write,
                     "Ultralytics YOLO-OBB: labels/*.txt normalised corners + data.yaml"),
    "cvat": _fmt("cvat", cvat, cvat.read, cvat.write,
                 "CVAT for images 1.1 XML with rotated boxes"),
}


def sniff_format(path: str | Path) -> str:
    """The name of the core format that ``path`` (a folder or a label file) is written in.

    :raises FormatError: when no core format matches (the error lists them).
    """
    p = Path(path)
    if p.is_dir():
        if (p / native.META_FILE).is_file():
            return "native"
        if (p / loop_original.CLASS_MAP).is_file() or any(
                loop_original.is_scene_file(f) for f in p.glob("scan_*.txt")):
            return "loop_original"
        if (p / yolo_obb.DATA_YAML).is_file() or ((p / "labels").is_dir() and (p / "images").is_dir()):
            return "yolo_obb"
        if (p / dota.LABELS).is_dir() or any((d / dota.LABELS).is_dir() for d in p.iterdir()
                                             if d.is_dir()):
            return "dota"
        if (p / cvat.XML_FILE).is_file() or len(list(p.glob("*.xml"))) == 1:
            return "cvat"
    elif p.is_file():
        if p.name == native.META_FILE or p.suffix == ".jsonl":
            return "native"
        if p.suffix == ".xml":
            return "cvat"
        if p.name == yolo_obb.DATA_YAML:
            return "yolo_obb"
        if p.name in (loop_original.CLASS_MAP, loop_original.RATIOS) or loop_original.is_scene_file(p):
            return "loop_original"
        if p.suffix == ".txt":
            if p.parent.name == dota.LABELS:
                return "dota"
            if "labels" in p.parent.parts:
                return "yolo_obb"
            return _sniff_text(p)
    else:
        raise FormatError(p, None, "no such file or folder", "check the path")
    raise FormatError(p, None, "cannot tell which format this is",
                      f"pass format= one of: {', '.join(CORE_FORMATS)}")


def _sniff_text(p: Path) -> str:
    """A stray ``.txt`` label file: YOLO rows have 9 fields, DOTA rows 9-10 ending in a name."""
    for line in p.read_text(encoding="utf-8", errors="replace").splitlines():
        tokens = line.split()
        if not tokens or ":" in tokens[0]:
            continue
        if len(tokens) == 9 and tokens[0].isdigit() and _is_number(tokens[8]):
            return "yolo_obb"
        if len(tokens) in (9, 10):
            return "dota"
        break
    raise FormatError(p, None, "cannot tell which format this text file is",
                      f"pass format= one of: {', '.join(CORE_FORMATS)}")


def _is_number(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def get_format(name: str):
    """The format object called ``name``: a core one, or one contributed by a plugin."""
    if name in CORE_FORMATS:
        return CORE_FORMATS[name]
    from loop_core.plugins import dataset_formats

    formats = dataset_formats()
    if name not in formats:
        raise ValueError(f"unknown dataset format {name!r}; choose one of: {', '.join(formats)}")
    return formats[name]


def load_labels(path: str | Path, format: str | None = None, classes=None,
                check_images: bool = True) -> Dataset:
    """Read labels in any supported format (a dataset folder or one label file).

    :param path: a dataset folder, or one label file (a CVAT XML, a DOTA/YOLO ``.txt``, a
        ``scan_XX.txt``, a native ``labels.jsonl`` or ``dataset.yaml``).
    :param format: a name of ``CORE_FORMATS`` (or of a plugin's format); sniffed from the path
        when None (:func:`sniff_format`).
    :param classes: the class table to read against (a Dataset, ClassInfo rows, names or a class
        file); instances of other classes are an error.
    :param check_images: when False, the formats that hold the image size in their labels
        (native, CVAT) accept missing images, e.g. first-frame labels whose frames come from a
        video; DOTA, YOLO-OBB and the original LOOP format read sizes from the images and always
        need them.
    """
    fmt = get_format(format or sniff_format(path))
    kwargs = {} if classes is None else {"classes": classes}
    if not check_images and "check_images" in inspect.signature(fmt.read).parameters:
        kwargs["check_images"] = False
    return fmt.read(path, **kwargs)


__all__ = ["CORE_FORMATS", "FormatError", "get_format", "load_labels", "sniff_format"]
