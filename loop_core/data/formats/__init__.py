"""Dataset formats: each has ``read(path, classes=None) -> Dataset`` and ``write(dataset, path)``.

``CORE_FORMATS`` maps the name of each of the core's formats to a
:class:`loop_core.kit.formats.Format` (``name``, ``read``, ``write``, ``description``,
``sniff``). They reach the rest of LOOP the way a plugin's formats do: the core's internal plugin
``loop_core.builtin`` returns them from the hook ``loop_dataset_formats``, and
:func:`get_format`, :func:`sniff_format` and :func:`load_labels` look formats up through the plugin
manager only (``loop_core.plugins.dataset_formats``). :func:`load_labels` reads labels in any of
them, telling the format from the path when it is not given (``loop label first=...`` uses it).
The formats are described, with examples, in ``docs/formats.md``.

Imports go one way: this package imports none of ``loop_core.plugins`` at import time (the
lookups import it when called), so ``plugins -> builtin -> data.formats`` has no cycle.
"""

from __future__ import annotations

from pathlib import Path

from loop_core.data.errors import FormatError
from loop_core.data.formats import cvat, dota, loop_original, native, yolo_obb
from loop_core.data.model import Dataset


# -- what each core format recognises (asked in this order: the order of CORE_FORMATS) ----------

def _sniff_native(p: Path) -> bool:
    if p.is_dir():
        return (p / native.META_FILE).is_file()
    return p.name == native.META_FILE or p.suffix == ".jsonl"


def _sniff_loop_original(p: Path) -> bool:
    if p.is_dir():
        return (p / loop_original.CLASS_MAP).is_file() or any(
            loop_original.is_scene_file(f) for f in p.glob("scan_*.txt"))
    return p.name in (loop_original.CLASS_MAP, loop_original.RATIOS) or loop_original.is_scene_file(p)


def _sniff_yolo_obb(p: Path) -> bool:
    if p.is_dir():
        return (p / yolo_obb.DATA_YAML).is_file() or ((p / "labels").is_dir() and (p / "images").is_dir())
    if p.name == yolo_obb.DATA_YAML:
        return True
    if p.suffix != ".txt" or p.parent.name == dota.LABELS:
        return False
    return "labels" in p.parent.parts or _sniff_text(p) == "yolo_obb"


def _sniff_dota(p: Path) -> bool:
    if p.is_dir():
        return (p / dota.LABELS).is_dir() or any((d / dota.LABELS).is_dir() for d in p.iterdir()
                                                 if d.is_dir())
    if p.suffix != ".txt":
        return False
    if p.parent.name == dota.LABELS:
        return True
    return "labels" not in p.parent.parts and _sniff_text(p) == "dota"


def _sniff_cvat(p: Path) -> bool:
    if p.is_dir():
        return (p / cvat.XML_FILE).is_file() or len(list(p.glob("*.xml"))) == 1
    return p.suffix == ".xml"


def _core(name, module, description, sniff):
    from loop_core.data.formats._common import Format

    return Format(name, module.read, module.write, description, sniff=sniff, module=module)


CORE_FORMATS = {
    "native": _core("native", native, "LOOP's own: dataset.yaml + scenes/<scene>/labels.jsonl",
                    _sniff_native),
    "loop_original": _core("loop_original", loop_original,
                           "the 2018 LOOP release: scan_XX.txt, class_map.txt, models_ratios.txt",
                           _sniff_loop_original),
    "yolo_obb": _core("yolo_obb", yolo_obb,
                      "Ultralytics YOLO-OBB: labels/*.txt normalised corners + data.yaml",
                      _sniff_yolo_obb),
    "dota": _core("dota", dota, "DOTA v1 text: labelTxt/<image>.txt, x1 y1 .. x4 y4 class difficult",
                  _sniff_dota),
    "cvat": _core("cvat", cvat, "CVAT for images 1.1 XML with rotated boxes", _sniff_cvat),
}
# listed in the historical order (native, loop_original, dota, yolo_obb, cvat); sniffed in the
# order above, where YOLO's folder marks are checked before DOTA's
CORE_FORMATS = {k: CORE_FORMATS[k] for k in ("native", "loop_original", "dota", "yolo_obb", "cvat")}
_SNIFF_ORDER = ("native", "loop_original", "yolo_obb", "dota", "cvat")


def sniff_format(path: str | Path, formats: dict | None = None) -> str:
    """The name of the format that ``path`` (a folder or a label file) is written in.

    Every installed format with a ``sniff`` is asked (:class:`loop_core.contracts.DatasetFormat`):
    the plugins' first, in the order they were registered, then the core's.

    :param formats: the formats to ask (default: ``loop_core.plugins.dataset_formats()``).
    :raises FormatError: when none matches (the error lists the formats).
    """
    from loop_core.contracts import format_sniffs

    p = Path(path)
    if not p.exists():
        raise FormatError(p, None, "no such file or folder", "check the path")
    if formats is None:
        from loop_core.plugins import dataset_formats

        formats = dataset_formats()
    core = [n for n in _SNIFF_ORDER if formats.get(n) is CORE_FORMATS[n]]
    order = [n for n in formats if n not in core] + core
    for name in order:
        if format_sniffs(formats[name], p):
            return name
    what = "this text file" if p.is_file() and p.suffix == ".txt" else "this"
    raise FormatError(p, None, f"cannot tell which format {what} is",
                      f"pass format= one of: {', '.join(formats)}")


def _sniff_text(p: Path) -> str | None:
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
    return None


def _is_number(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def get_format(name: str):
    """The format called ``name``, among the installed ones (the core's and the plugins', all
    through the hook ``loop_dataset_formats``)."""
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
    :param format: the name of an installed format (the core's or a plugin's); sniffed from the path
        when None (:func:`sniff_format`).
    :param classes: the class table to read against (a Dataset, ClassInfo rows, names or a class
        file); instances of other classes are an error.
    :param check_images: when False, the formats that hold the image size in their labels
        (native, CVAT) accept missing images, e.g. first-frame labels whose frames come from a
        video; DOTA, YOLO-OBB and the original LOOP format read sizes from the images and always
        need them.
    """
    from loop_core.contracts import reads_without_images

    fmt = get_format(format or sniff_format(path))
    kwargs = {} if classes is None else {"classes": classes}
    if not check_images and reads_without_images(fmt):
        kwargs["check_images"] = False
    return fmt.read(path, **kwargs)


__all__ = ["CORE_FORMATS", "FormatError", "get_format", "load_labels", "sniff_format"]
