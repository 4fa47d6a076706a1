"""Pieces every format module shares: the class table, the sidecar, image sizes, safe writes.

Readers parse their files into :class:`RawFrame` (class *names*, OBBs and the file/line each
instance came from) and call :func:`finish`, which settles the class table once for the whole
dataset and turns names into indices; an instance whose class is not in the table raises a
:class:`FormatError` at its own file and line.

The class table of a read dataset comes, in this order of precedence, from

1. the ``classes`` argument of ``read`` (a :class:`Dataset`, a list of :class:`ClassInfo`, a list
   of names, or the path of a class file: see :func:`coerce_classes`);
2. the format's own class list (YOLO ``data.yaml`` names, CVAT ``<labels>``, LOOP's
   ``class_map.txt``);
3. the LOOP sidecar ``loop.yaml`` that every LOOP writer puts beside an export;
4. the class names met in the labels, sorted.

A class known only by name gets its ratio, symmetry and textured flag from the sidecar when it
lists that name, else from the format (``models_ratios.txt``), else ratio = the median ``w / h``
of its labelled boxes, symmetry 1, not textured.

Writers build a :class:`WritePlan` (every byte of every label file formatted in memory first),
then commit it file by file through :mod:`loop_core.io`: a failure while formatting leaves the
disk untouched, and a failure while committing leaves each file either old or new, never torn.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import yaml

from loop_core.data.errors import FormatError
from loop_core.data.model import SYMMETRY_ORDERS, ClassInfo, Dataset, Frame, Scene
from loop_core.io import atomic_open, atomic_write_text

SIDECAR_FILE = "loop.yaml"
SIDECAR_FORMAT = "loop-sidecar"
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


# -- numbers --------------------------------------------------------------------------------

def fmt(value: float) -> str:
    """A float as text with 12 significant digits (round trips pixels to far below 1e-6)."""
    return format(float(value), ".12g")


def parse_floats(tokens: Sequence[str], path: Path, line: int | None, what: str) -> list[float]:
    """``tokens`` as finite floats, or a :class:`FormatError` that names the bad token."""
    out = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise FormatError(path, line, f"{what}: {tok!r} is not a number",
                              "fix or delete this line") from None
        if not math.isfinite(v):
            raise FormatError(path, line, f"{what}: {tok!r} is NaN or infinite",
                              "every coordinate must be a finite number; fix or delete the box")
        out.append(v)
    return out


def read_text(path: Path) -> str:
    """The text of a label/config file, strictly UTF-8 (a UTF-8 BOM is allowed).

    Latin-1, UTF-16, binary or NUL-holding files raise a :class:`FormatError` that names the
    line of the first bad byte, never a bare ``UnicodeDecodeError``.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FormatError(path, None, f"cannot read: {exc.strerror}", "check the path") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        kind = ("UTF-16 text" if data[:2] in (b"\xff\xfe", b"\xfe\xff") else
                f"not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})")
        raise FormatError(path, line, f"{kind}; LOOP reads UTF-8 only",
                          "save the file as UTF-8 (e.g. `iconv -f latin1 -t utf-8`)") from None
    if "\x00" in text:
        line = text[:text.index("\x00")].count("\n") + 1
        raise FormatError(path, line, "binary data (a NUL byte), not a text file",
                          "point at the label/config file itself, saved as UTF-8 text")
    return text


def clean_name(name: str) -> str:
    """A label name from a foreign tool as a LOOP class name (spaces become underscores)."""
    return "_".join(str(name).split())


# -- names and paths that must stay inside the dataset ----------------------------------------

def folder_name_problem(name) -> str | None:
    """Why ``name`` cannot be one folder name inside a dataset (``None`` when it can)."""
    if not isinstance(name, str) or not name.strip():
        return f"name {name!r} is empty or not a string"
    if "/" in name or "\\" in name or name in (".", "..") or "\x00" in name or ":" in name[:2]:
        return f"name {name!r} is not one folder name (no '/', '\\', '.', '..' or drive)"
    return None


def check_folder_name(name, path: Path, line: int | None, what: str = "scene") -> str:
    """``name`` if it is a plain folder name, else a :class:`FormatError` at ``path:line``."""
    problem = folder_name_problem(name)
    if problem:
        raise FormatError(path, line, f"{what} {problem}: it would leave the dataset folder",
                          f"give the {what} a plain name, e.g. wood_00")
    return name


def relative_path_problem(rel) -> str | None:
    """Why ``rel`` is not a relative path that stays under its root (``None`` when it is)."""
    if not isinstance(rel, str) or not rel:
        return f"path {rel!r} is empty or not a string"
    norm = rel.replace("\\", "/")
    if norm.startswith("/") or (len(norm) > 1 and norm[1] == ":") or "\x00" in norm:
        return f"path {rel!r} is absolute"
    if ".." in norm.split("/"):
        return f"path {rel!r} has a '..' component"
    return None


def check_relative(rel, path: Path, line: int | None, what: str = "image") -> str:
    """``rel`` if it is relative and stays under the dataset root, else a :class:`FormatError`."""
    problem = relative_path_problem(rel)
    if problem:
        raise FormatError(path, line, f"{what} {problem}: it leaves the dataset folder",
                          f"write the {what} path relative to the dataset folder, inside it "
                          "(move the file into the dataset)")
    return rel


def check_integer(value, path: Path, line: int | None, what: str) -> int:
    """A whole number (``320`` or ``320.0``); ``320.7``, ``true`` or ``"320"`` are refused."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            (isinstance(value, float) and not (math.isfinite(value) and value == int(value))):
        raise FormatError(path, line, f"non-integer {what}: {value!r} is not a whole number",
                          f"write {what} as an integer")
    return int(value)


def check_unique_images(frames: Iterable[tuple[str, Path, int | None]], root: Path) -> None:
    """Refuse two frames of one dataset naming the same image (each ``(image, file, line)``)."""
    seen: dict[str, tuple[Path, int | None]] = {}
    for image, path, line in frames:
        key = os.path.normcase(os.path.normpath(os.path.join(str(root), image)))
        if key in seen:
            first = seen[key]
            where = f"{first[0]}:{first[1]}" if first[1] is not None else str(first[0])
            raise FormatError(path, line, f"image {image!r} is listed twice (first at {where})",
                              "keep one entry per image; delete the duplicate")
        seen[key] = (path, line)


# -- a format made of functions ------------------------------------------------------------------

@dataclass(frozen=True)
class Format:
    """A dataset format (:class:`loop_core.contracts.DatasetFormat`) made of functions.

    :param name: what users pass as ``format=`` / ``first_format=``.
    :param read: ``read(path, classes=None[, check_images=True]) -> Dataset``.
    :param write: ``write(dataset, path) -> None``.
    :param description: one line for listings.
    :param sniff: ``sniff(path) -> bool``, whether a folder or label file is in this format;
        ``None``: never claims a path (the format is used only when named).
    :param module: the module that implements it (for listings and tests).
    """

    name: str
    read: Callable[..., Any]
    write: Callable[..., None]
    description: str = ""
    sniff: Callable[[Path], bool] | None = field(default=None)
    module: ModuleType | None = None

    def __post_init__(self):
        if self.sniff is None:  # the contract's default: a format without sniff never claims
            object.__setattr__(self, "sniff", _never_sniffs)


def _never_sniffs(path: Path) -> bool:
    return False



# -- raw records ------------------------------------------------------------------------------

@dataclass
class RawFrame:
    """A frame as a reader found it: classes still by name, each instance with its file/line.

    ``obb`` is ``(N, 5)`` float64 (LOOP convention), ``visibility`` ``(N,)``, ``names`` and
    ``lines`` have N entries; ``label_path`` is the file the instances came from.
    """

    image: str
    width: int
    height: int
    label_path: Path
    names: list[str] = field(default_factory=list)
    obb: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    visibility: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lines: list[int | None] = field(default_factory=list)


@dataclass
class RawScene:
    name: str
    frames: list[RawFrame] = field(default_factory=list)
    meta: dict = field(default_factory=dict)


def check_boxes(obb: np.ndarray, path: Path, lines: Sequence[int | None]) -> None:
    """Reject NaN/inf and non-positive sizes in ``obb (N, 5)``; the error names the line."""
    obb = np.asarray(obb, dtype=np.float64).reshape(-1, 5)
    bad_value = ~np.isfinite(obb).all(axis=1)
    bad_size = ~bad_value & ~((obb[:, 2] > 1e-9) & (obb[:, 3] > 1e-9))
    if bad_value.any():
        i = int(np.flatnonzero(bad_value)[0])
        raise FormatError(path, lines[i], f"box has NaN or infinite values {obb[i].tolist()}",
                          "fix or delete the box")
    if bad_size.any():
        i = int(np.flatnonzero(bad_size)[0])
        raise FormatError(path, lines[i], f"box has zero or negative size "
                          f"(w={obb[i, 2]:.6g}, h={obb[i, 3]:.6g})",
                          "a box needs a positive width and height; fix its corners or delete it")


# -- class tables ---------------------------------------------------------------------------------

def class_from_row(row, path: Path, line: int | None) -> ClassInfo:
    """One class-table row (``{name, ratio, symmetry, textured}``) as :class:`ClassInfo`."""
    if not isinstance(row, dict) or "name" not in row:
        raise FormatError(path, line, f"class entry {row!r} is not a mapping with a 'name'",
                          "each class needs name, ratio (w/h), symmetry (0, 1, 2, 4), textured")
    if "ratio" not in row:
        raise FormatError(path, line, f"class {row['name']!r} has no ratio",
                          "give each class its ratio w/h in the nominal pose, e.g. ratio: 2.5")
    name, ratio = row["name"], row["ratio"]
    symmetry, textured = row.get("symmetry", 1), row.get("textured", False)
    if not isinstance(name, str):
        raise FormatError(path, line, f"class name {name!r} is not a string", "quote the name")
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)):
        raise FormatError(path, line, f"class {name!r}: ratio {ratio!r} is not a number",
                          "write the ratio w/h as a number, e.g. ratio: 2.5")
    if isinstance(symmetry, bool) or not isinstance(symmetry, (int, float)) \
            or symmetry not in SYMMETRY_ORDERS:
        raise FormatError(path, line, f"class {name!r}: symmetry {symmetry!r} is not one of "
                          f"{SYMMETRY_ORDERS}", "write symmetry: 0, 1, 2 or 4")
    if not isinstance(textured, bool):
        raise FormatError(path, line, f"class {name!r}: textured {textured!r} is not a boolean",
                          "write textured: true or textured: false (unquoted)")
    try:
        return ClassInfo(name, float(ratio), int(symmetry), textured)
    except (TypeError, ValueError) as exc:
        raise FormatError(path, line, f"class entry {row.get('name')!r} is invalid: {exc}",
                          f"ratio must be a positive number (w/h), symmetry one of {SYMMETRY_ORDERS}"
                          ) from None


def class_row(c: ClassInfo) -> dict:
    return {"name": c.name, "ratio": float(c.ratio), "symmetry": int(c.symmetry),
            "textured": bool(c.textured)}


#: The most nodes that YAML aliases (``*name``) may add to a file when expanded: an alias bomb
#: (each level aliasing the one above several times) grows exponentially, and every reader of
#: the data (a scene's fingerprint, a JSON record) would expand it.
YAML_ALIAS_LIMIT = 100_000


def load_yaml(path: Path):
    """``(data, root_node)`` of a YAML file; a syntax error is a :class:`FormatError` at its
    line, and so are aliases that expand to more than :data:`YAML_ALIAS_LIMIT` nodes beyond the
    file's own, or that refer to themselves."""
    text = read_text(path)
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        check_aliases(node, path)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = None if mark is None else mark.line + 1
        raise FormatError(path, line, f"invalid YAML: {getattr(exc, 'problem', exc)}",
                          "fix the syntax; the file may be truncated") from None
    except RecursionError:
        raise FormatError(path, None, "YAML nested too deep to read",
                          "write the file with less nesting") from None
    return data, node


def check_aliases(root, path: Path, limit: int = YAML_ALIAS_LIMIT) -> None:
    """Refuse a composed YAML whose aliases expand it by more than ``limit`` nodes, or refer to
    a node that holds them (a cycle), before anything expands it (iterative: no recursion)."""
    if root is None:
        return
    size: dict[int, int] = {}  # node id -> nodes under it, aliases expanded
    open_: set[int] = set()
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        children = ([n for pair in node.value for n in pair] if isinstance(node, yaml.MappingNode)
                    else list(node.value) if isinstance(node, yaml.SequenceNode) else [])
        if done:
            open_.discard(key)
            size[key] = 1 + sum(size[id(c)] for c in children)
            continue
        if key in size:
            continue
        if key in open_:
            line = node.start_mark.line + 1 if node.start_mark else None
            raise FormatError(path, line, "a YAML alias refers to a node that holds it (a cycle)",
                              "write the value out instead of an alias")
        open_.add(key)
        stack.append((node, True))
        for child in children:
            if id(child) in open_:
                line = child.start_mark.line + 1 if child.start_mark else None
                raise FormatError(path, line, "a YAML alias refers to a node that holds it "
                                  "(a cycle)", "write the value out instead of an alias")
            if id(child) not in size:
                stack.append((child, False))
    own = len(size)  # distinct nodes: the file's own
    if size[id(root)] - own > limit:
        raise FormatError(path, None, f"its YAML aliases expand it to {size[id(root)]} nodes, "
                          f"{size[id(root)] - own} more than its own {own}: over the limit of "
                          f"{limit} (an alias bomb?)", "write the values out instead of aliases")


def item_lines(node, key: str) -> list[int | None]:
    """1-based lines of the items of the sequence under top-level ``key`` of a composed YAML."""
    if not isinstance(node, yaml.MappingNode):
        return []
    for k, v in node.value:
        if getattr(k, "value", None) == key and isinstance(v, yaml.SequenceNode):
            return [item.start_mark.line + 1 for item in v.value]
    return []


def key_line(node, key: str) -> int | None:
    """1-based line of top-level ``key`` in a composed YAML mapping (None when absent)."""
    if isinstance(node, yaml.MappingNode):
        for k, _ in node.value:
            if getattr(k, "value", None) == key:
                return k.start_mark.line + 1
    return None


def parse_class_list(rows, path: Path, lines: Sequence[int | None] = (),
                     allow_names: bool = False) -> list:
    """A YAML class list as :class:`ClassInfo` rows (``{name, ratio, symmetry, textured}``).

    :param allow_names: also accept bare names (returned as ``str``: their ratio is settled
        later, see :func:`resolve_class_table`).
    """
    if not isinstance(rows, list) or not rows:
        raise FormatError(path, None, "no class list ('classes:' must be a non-empty list)",
                          "add a class table: - {name: glue, ratio: 2.5, symmetry: 1, textured: true}")
    out = []
    for i, row in enumerate(rows):
        line = lines[i] if i < len(lines) else None
        if isinstance(row, str) and allow_names:
            out.append(clean_name(row))
        else:
            out.append(class_from_row(row, path, line))
    names = [c if isinstance(c, str) else c.name for c in out]
    for i, n in enumerate(names):
        if names.index(n) != i:
            raise FormatError(path, lines[i] if i < len(lines) else None,
                              f"class {n!r} is listed twice", "give every class a unique name")
    return out


def load_class_file(path: str | Path) -> list[ClassInfo | str]:
    """A class table from a file.

    * ``.yaml``/``.yml``: a LOOP ``dataset.yaml`` or sidecar (``classes:`` rows), or an
      Ultralytics ``data.yaml`` (``names:`` list or ``{id: name}``);
    * ``.json``: ``{"0": "name", ...}`` (LOOP's ``class_map.txt``) or a list of names;
    * anything else: one class name per line (``#`` comments and blank lines skipped), the
      usual DOTA class list.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "class file does not exist",
                          "pass an existing file, a list of names or a Dataset as classes=")
    if path.suffix in (".yaml", ".yml"):
        data, node = load_yaml(path)
        if isinstance(data, dict) and "classes" in data:
            return parse_class_list(data["classes"], path, item_lines(node, "classes"),
                                    allow_names=True)
        if isinstance(data, dict) and "names" in data:
            return names_from_mapping(data["names"], path, key_line(node, "names"))
        raise FormatError(path, None, "no 'classes:' or 'names:' key",
                          "use a LOOP dataset.yaml/loop.yaml or an Ultralytics data.yaml")
    if path.suffix == ".json" or path.name == "class_map.txt":
        import json

        try:
            data = json.loads(read_text(path))
        except json.JSONDecodeError as exc:
            raise FormatError(path, exc.lineno, f"not valid JSON ({exc.msg})",
                              'write {"0": "name", ...}') from None
        return names_from_mapping(data, path, None)
    names = []
    for lineno, line in enumerate(read_text(path).splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if len(line.split()) != 1:
            raise FormatError(path, lineno, f"{line!r} is not one class name",
                              "write one class name per line, without spaces")
        if line in names:
            raise FormatError(path, lineno, f"class {line!r} is listed twice",
                              "give every class a unique name")
        names.append(line)
    if not names:
        raise FormatError(path, None, "no class names in the file", "write one name per line")
    return names


def names_from_mapping(data, path: Path, line: int | None) -> list[str]:
    """``[name, ...]`` or ``{id: name}`` (ids 0..K-1, any order) as a list of clean names."""
    if isinstance(data, list):
        names = [clean_name(n) for n in data]
    elif isinstance(data, dict):
        try:
            items = sorted((int(k), v) for k, v in data.items())
        except (TypeError, ValueError):
            raise FormatError(path, line, "class ids must be integers",
                              'write {0: name, 1: other}') from None
        items = [(k, v) for k, v in items if k >= 0]  # the original LOOP maps -1 to nothing
        if [k for k, _ in items] != list(range(len(items))):
            raise FormatError(path, line, f"class ids {[k for k, _ in items]} are not 0..K-1",
                              "number the classes 0, 1, 2, ... without gaps")
        names = [clean_name(v) for _, v in items]
    else:
        raise FormatError(path, line, "class names must be a list or an {id: name} mapping")
    if not names or any(not n for n in names) or len(set(names)) != len(names):
        raise FormatError(path, line, f"class names {names} are empty or not unique",
                          "give every class a unique, non-empty name")
    return names


def coerce_classes(classes) -> list[ClassInfo | str] | None:
    """The ``classes=`` argument of every reader as a list of :class:`ClassInfo` or names.

    Accepts ``None``, a :class:`Dataset`, a path (:func:`load_class_file`) or a sequence of
    :class:`ClassInfo`, names or ``{name, ratio, ...}`` mappings.
    """
    if classes is None:
        return None
    if isinstance(classes, Dataset):
        return list(classes.classes)
    if isinstance(classes, (str, os.PathLike)):
        return load_class_file(classes)
    out: list[ClassInfo | str] = []
    for c in classes:
        if isinstance(c, ClassInfo):
            out.append(c)
        elif isinstance(c, str):
            out.append(clean_name(c))
        elif isinstance(c, dict):
            if "name" not in c or "ratio" not in c:
                raise TypeError(f"classes= mapping {c!r} needs at least 'name' and 'ratio'")
            try:  # the same strict row rules as a dataset.yaml (no quiet coercion)
                out.append(class_from_row(c, Path("classes="), None))
            except FormatError as exc:
                raise ValueError(f"classes= entry {c!r}: {exc.problem}") from None
        else:
            raise TypeError(f"classes= entries must be ClassInfo, names or mappings, got {c!r}")
    names = [c.name if isinstance(c, ClassInfo) else c for c in out]
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"classes= must list unique class names, got {names}")
    return out


def resolve_class_table(given: list[ClassInfo | str] | None, format_names: list[str] | None,
                        sidecar: list[ClassInfo] | None, observed: dict[str, list[float]],
                        format_ratios: dict[str, float] | None = None) -> list[ClassInfo]:
    """Settle the class table (precedence in the module docstring)."""
    if given is not None:
        entries = list(given)
    elif format_names is not None:
        entries = list(format_names)
    elif sidecar:
        entries = list(sidecar)
    else:
        entries = sorted(observed)
    by_sidecar = {c.name: c for c in sidecar or []}
    format_ratios = format_ratios or {}
    table = []
    for e in entries:
        if isinstance(e, ClassInfo):
            table.append(e)
        elif e in by_sidecar:
            table.append(by_sidecar[e])
        elif e in format_ratios:
            table.append(ClassInfo(e, format_ratios[e]))
        else:
            seen = observed.get(e) or []
            table.append(ClassInfo(e, float(np.median(seen)) if seen else 1.0))
    return table


# -- sidecar ----------------------------------------------------------------------------------

@dataclass
class Sidecar:
    """What LOOP writes beside a foreign-format export so a round trip keeps everything."""

    classes: list[ClassInfo] | None = None
    scene_meta: dict[str, dict] = field(default_factory=dict)
    name: str | None = None


def read_sidecar(folder: Path) -> Sidecar:
    """``folder/loop.yaml`` if present (an empty :class:`Sidecar` if not)."""
    path = Path(folder) / SIDECAR_FILE
    if not path.is_file():
        return Sidecar()
    data, node = load_yaml(path)
    if not isinstance(data, dict) or data.get("format") != SIDECAR_FORMAT:
        raise FormatError(path, 1, f"not a LOOP sidecar (format: {SIDECAR_FORMAT} missing)",
                          "delete or rename this file; LOOP writes it beside its exports")
    classes = None
    if "classes" in data:
        classes = parse_class_list(data["classes"], path, item_lines(node, "classes"))
    scenes = data.get("scenes") or {}
    if not isinstance(scenes, dict) or not all(isinstance(v, dict) for v in scenes.values()):
        raise FormatError(path, key_line(node, "scenes"), "'scenes' must map scene names to meta",
                          "write scenes: {wood_00: {split: train}}")
    return Sidecar(classes, {str(k): dict(v) for k, v in scenes.items()}, data.get("name"))


def sidecar_text(dataset: Dataset) -> str:
    body = {"format": SIDECAR_FORMAT, "version": 1, "name": dataset.name,
            "classes": [class_row(c) for c in dataset.classes],
            "scenes": {s.name: dict(s.meta) for s in dataset.scenes}}
    header = ("# Written by LOOP beside a foreign-format export: the full class table and scene\n"
              "# metadata that the format itself cannot hold. Optional when reading.\n")
    return header + yaml.safe_dump(body, sort_keys=False, default_flow_style=None)


# -- finishing a read ---------------------------------------------------------------------------

def finish(raw_scenes: Iterable[RawScene], root: Path, name: str, classes=None,
           format_names: list[str] | None = None, sidecar: Sidecar | None = None,
           format_ratios: dict[str, float] | None = None) -> Dataset:
    """Raw scenes -> :class:`Dataset` (class table settled, names -> indices, errors located)."""
    raw_scenes = list(raw_scenes)
    sidecar = sidecar or Sidecar()
    observed: dict[str, list[float]] = {}
    for s in raw_scenes:
        for f in s.frames:
            for n, box in zip(f.names, f.obb):
                observed.setdefault(n, []).append(box[2] / box[3])
    given = coerce_classes(classes)
    table = resolve_class_table(given, format_names, sidecar.classes, observed, format_ratios)
    index = {c.name: i for i, c in enumerate(table)}
    for s in raw_scenes:
        where = s.frames[0].label_path if s.frames else root
        check_folder_name(s.name, where, None)
    check_unique_images(((f.image, f.label_path, f.lines[0] if f.lines else None)
                         for s in raw_scenes for f in s.frames), root)
    scenes = []
    for s in raw_scenes:
        frames = []
        for f in s.frames:
            cls = np.empty(len(f.names), dtype=np.int64)
            for j, n in enumerate(f.names):
                if n not in index:
                    raise FormatError(f.label_path, f.lines[j], f"unknown class {n!r}",
                                      f"use one of: {', '.join(index)} (or pass classes=...)")
                cls[j] = index[n]
            frames.append(Frame(f.image, f.width, f.height, f.obb.reshape(-1, 5), cls,
                                np.asarray(f.visibility, dtype=np.float64)))
        # the sidecar's meta is what the writer had; the format's own guess only without it
        meta = dict(sidecar.scene_meta[s.name] if s.name in sidecar.scene_meta else s.meta)
        scenes.append(Scene(s.name, frames, meta))
    return Dataset(table, scenes, root, sidecar.name or name)


# -- images ---------------------------------------------------------------------------------------

#: The most pixels of an image LOOP reads (40 MP, as ``loop serve``'s ``max_pixels``): decoded
#: and converted it takes about 48 bytes a pixel (108 MP took 6 GB).
MAX_IMAGE_PIXELS = 40_000_000


def check_image_pixels(path, width: int, height: int, line: int | None = None) -> None:
    """A :class:`FormatError` naming ``path`` when a ``width`` x ``height`` image is over
    :data:`MAX_IMAGE_PIXELS`."""
    if int(width) * int(height) > MAX_IMAGE_PIXELS:
        raise FormatError(path, line, f"an image of {width}x{height} = {int(width) * int(height)} "
                          f"pixels, over the limit of {MAX_IMAGE_PIXELS} ({MAX_IMAGE_PIXELS / 1e6:g} MP)",
                          "resize the images (cv2.resize, or the camera's resolution)")


def read_color_image(path: Path):
    """The BGR image at ``path`` (``cv2.imread``), or ``None`` when it cannot be read; over
    :data:`MAX_IMAGE_PIXELS` by its header (before decoding: a small file may claim a huge
    image) or decoded, a :class:`FormatError`."""
    import cv2

    size = image_size(path)
    if size is not None:
        check_image_pixels(path, *size)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is not None:
        check_image_pixels(path, image.shape[1], image.shape[0])
    return image


def read_image(path: Path):
    """The BGR image ``(H, W, 3)`` uint8 at ``path``; a :class:`FormatError` when it cannot be
    read or is over :data:`MAX_IMAGE_PIXELS` (:func:`read_color_image`)."""
    image = read_color_image(path)
    if image is None:
        raise FormatError(path, None, "cannot read image (missing, empty or not an image)",
                          "restore the image, or remove its frame from the labels")
    return image


def image_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` of an image file from its header, or ``None`` if it cannot be read."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow ships with torchvision
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        return None if img is None else (int(img.shape[1]), int(img.shape[0]))
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Image.DecompressionBombError:  # Pillow's own limit, far over LOOP's
        raise FormatError(path, None, f"an image of more than {2 * Image.MAX_IMAGE_PIXELS} "
                          f"pixels (Pillow's limit), over the limit of {MAX_IMAGE_PIXELS} "
                          f"({MAX_IMAGE_PIXELS / 1e6:g} MP)",
                          "resize the images (cv2.resize, or the camera's resolution)") from None
    except (OSError, SyntaxError, ValueError):
        return None


def find_image(folder: Path, stem: str) -> Path | None:
    """The image ``folder/stem.<ext>`` for a known extension, or None."""
    for ext in IMAGE_EXTENSIONS:
        for cand in (folder / f"{stem}{ext}", folder / f"{stem}{ext.upper()}"):
            if cand.is_file():
                return cand
    return None


def relpath(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` as a POSIX string (absolute if it is not under root)."""
    try:
        return Path(os.path.relpath(path, root)).as_posix() if _under(path, root) else str(path)
    except ValueError:  # different drives on Windows
        return str(path)


def _under(path: Path, root: Path) -> bool:
    try:
        Path(os.path.abspath(path)).relative_to(os.path.abspath(root))
        return True
    except ValueError:
        return False


# -- writing --------------------------------------------------------------------------------------

def check_writable(dataset: Dataset) -> None:
    """Refuse to write a dataset whose boxes, classes or scene names are invalid (nothing is
    written): a scene name is a folder name, so ``../x`` would write outside the output."""
    names = [s.name for s in dataset.scenes]
    for s in dataset.scenes:
        problem = folder_name_problem(s.name)
        if problem:
            raise ValueError(f"scene {problem}: it cannot be a folder inside the output")
        check_scene(s, dataset.num_classes)
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate scene names: {names}")


def check_scene(scene: Scene, num_classes: int) -> None:
    """Raise ``ValueError`` naming the frame when a box is NaN/inf, not positive or of no class."""
    for i, f in enumerate(scene.frames):
        where = f"scene {scene.name!r}, frame {i} ({f.image})"
        if f.width <= 0 or f.height <= 0:
            raise ValueError(f"{where}: image size must be positive, got {f.width}x{f.height}")
        if len(f) == 0:
            continue
        if not np.isfinite(f.obb).all():
            raise ValueError(f"{where}: a box has NaN or infinite values")
        if not ((f.obb[:, 2] > 0) & (f.obb[:, 3] > 0)).all():
            raise ValueError(f"{where}: a box has zero or negative size")
        if f.cls.min() < 0 or f.cls.max() >= num_classes:
            raise ValueError(f"{where}: class index outside 0..{num_classes - 1}")
        if not (np.isfinite(f.visibility).all() and (f.visibility >= 0).all()
                and (f.visibility <= 1).all()):
            raise ValueError(f"{where}: visibility must lie in [0, 1]")


def unique_names(frames: Sequence[Frame], ext_of=None) -> list[str]:
    """A file name per frame, unique within the list (the image's own name when possible)."""
    names, seen = [], set()
    for i, f in enumerate(frames):
        base = Path(f.image).name
        if ext_of is not None:
            base = Path(base).stem + ext_of(f)
        if Path(base).stem.lower() in seen:  # label files are named after the image's stem
            base = f"{i:06d}_{base}"
        seen.add(Path(base).stem.lower())
        names.append(base)
    return names


class WritePlan:
    """Files to put on disk, formatted in memory first, committed one atomic write each.

    Images (copies) go first, label files next, metadata last, so a reader never finds a
    metadata file that names label files not yet written.
    """

    def __init__(self, root: str | Path | None = None):
        """:param root: the output folder; :meth:`commit` refuses any file outside it."""
        self.root = None if root is None else Path(root)
        self._copies: list[tuple[Path, Path]] = []
        self._texts: list[tuple[Path, str]] = []
        self._meta: list[tuple[Path, str]] = []
        self._dirs: list[Path] = []

    def copy(self, dst: Path, src: Path) -> None:
        self._copies.append((Path(dst), Path(src)))

    def text(self, path: Path, text: str) -> None:
        self._texts.append((Path(path), text))

    def meta(self, path: Path, text: str) -> None:
        self._meta.append((Path(path), text))

    def mkdir(self, path: Path) -> None:
        self._dirs.append(Path(path))

    def commit(self, desc: str = "writing") -> None:
        if self.root is not None:
            outside = [p for p in [d for d, _ in self._copies] + [p for p, _ in self._texts]
                       + [p for p, _ in self._meta] + self._dirs if not _under(p, self.root)]
            if outside:
                raise ValueError(f"{len(outside)} file(s) would be written outside {self.root}, "
                                 f"e.g. {outside[0]}; nothing was written")
        missing = [src for _, src in self._copies if not src.is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} source image(s) missing, e.g. {missing[0]}; "
                                    "nothing was written (restore them or write labels only "
                                    "with copy_images=False)")
        for d in self._dirs:
            d.mkdir(parents=True, exist_ok=True)
        from tqdm import tqdm

        total = len(self._copies) + len(self._texts) + len(self._meta)
        with tqdm(total=total, desc=desc, unit="file", disable=total < 200, leave=False) as bar:
            for dst, src in self._copies:
                if not (dst.exists() and os.path.samefile(dst, src)):
                    with atomic_open(dst, "wb") as out, open(src, "rb") as inp:
                        shutil.copyfileobj(inp, out)
                bar.update()
            for path, text in self._texts + self._meta:
                atomic_write_text(path, text)
                bar.update()
