"""CVAT for images 1.1 XML (rotated rectangles, 4-point polygons/points), read and written.

CVAT's rotated box is ``<box label xtl ytl xbr ybr rotation>``: ``(xtl, ytl, xbr, ybr)`` is the box
*before* rotation and ``rotation`` (degrees, ``[0, 360)``, default 0) turns it about its centre,
clockwise on screen. CVAT's own exporters (its dataset manager / Datumaro) rebuild the corners as
``c + R(rotation) @ (p - c)`` with ``R = [[cos, -sin], [sin, cos]]`` in y-down pixels, taking the
unrotated corners in the order top-left, top-right, bottom-right, bottom-left. That is exactly
LOOP's convention (``loop_core.geometry``), so the mapping is one to one:

    cx, cy = (xtl + xbr) / 2, (ytl + ybr) / 2       w = xbr - xtl     h = ybr - ytl
    theta  = radians(rotation)                       (the heading is the box's own x axis)

``<polygon>`` and ``<points>`` shapes with exactly 4 points are read as corners (first edge =
heading); with another count they are an error. Other shapes (polylines, ellipses, masks,
cuboids, skeletons) and image tags are skipped with a warning that names their line.

Layout: ``annotations.xml`` with ``images/<name>`` beside it (CVAT's export with images). LOOP
writes each image as ``<scene>/<file>`` and reads a name's first folder as its scene (names
without a folder go to a scene named after the task, or the XML file). Visibility is written as
a text attribute ``visibility`` on each box (declared in the labels), read back when present
(otherwise 1.0); ``occluded`` is written as ``visibility < 1`` and ignored on read. Label names
with spaces become underscores. CVAT *for video* (``<track>``) is refused: export the task as
CVAT for images 1.1.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from xml.parsers import expat
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from loop_core.data.errors import FormatError
from loop_core.data.formats._common import (SIDECAR_FILE, RawFrame, RawScene, WritePlan,
                                            check_boxes, check_relative, check_writable, clean_name,
                                            finish, fmt, image_size, parse_floats, read_sidecar,
                                            sidecar_text, unique_names)
from loop_core.data.model import Dataset
from loop_core.geometry import corners_to_obb, normalize_angle

NAME = "cvat"
XML_FILE = "annotations.xml"
IMAGES = "images"
VIS_ATTRIBUTE = "visibility"
_SKIPPED = ("polyline", "ellipse", "mask", "cuboid", "skeleton", "tag")


@dataclass
class Element:
    """A parsed XML element with the 1-based line it starts on."""

    tag: str
    attrib: dict
    line: int
    children: list["Element"] = field(default_factory=list)
    text: str = ""

    def find(self, tag: str) -> "Element | None":
        return next((c for c in self.children if c.tag == tag), None)

    def iter(self, tag: str):
        for c in self.children:
            if c.tag == tag:
                yield c
            yield from c.iter(tag)


def parse_xml(path: Path) -> Element:
    """Parse ``path`` keeping line numbers; bad or truncated XML is a :class:`FormatError`."""
    parser = expat.ParserCreate()
    stack: list[Element] = []
    top: list[Element] = []

    def start(tag, attrs):
        el = Element(tag, attrs, parser.CurrentLineNumber)
        (stack[-1].children if stack else top).append(el)
        stack.append(el)

    def end(tag):
        stack.pop()

    def chars(data):
        if stack:
            stack[-1].text += data

    parser.StartElementHandler, parser.EndElementHandler = start, end
    parser.CharacterDataHandler = chars
    try:
        with open(path, "rb") as fh:
            parser.ParseFile(fh)
    except expat.ExpatError as exc:
        raise FormatError(path, exc.lineno, f"invalid XML: {expat.ErrorString(exc.code)}",
                          "the file may be truncated; export it again from CVAT") from None
    if not top:
        raise FormatError(path, None, "empty XML document", "export the task again")
    return top[0]


def _float_attr(el: Element, key: str, path: Path, default: float | None = None) -> float:
    if key not in el.attrib:
        if default is not None:
            return default
        raise FormatError(path, el.line, f"<{el.tag}> has no {key!r} attribute",
                          "export again as CVAT for images 1.1")
    return parse_floats([el.attrib[key]], path, el.line, f"<{el.tag}> {key}")[0]


def _visibility(el: Element, path: Path) -> float:
    for a in el.iter("attribute"):
        if a.attrib.get("name") == VIS_ATTRIBUTE:
            v = parse_floats([a.text.strip()], path, a.line, "visibility")[0]
            if not 0.0 <= v <= 1.0:
                raise FormatError(path, a.line, f"visibility {v} is outside [0, 1]")
            return v
    return 1.0


def _shape_obb(el: Element, path: Path) -> np.ndarray:
    if el.tag == "box":
        xtl, ytl, xbr, ybr = (_float_attr(el, k, path) for k in ("xtl", "ytl", "xbr", "ybr"))
        rot = _float_attr(el, "rotation", path, default=0.0)
        if xbr - xtl <= 0 or ybr - ytl <= 0:
            raise FormatError(path, el.line, f"box has zero or negative size "
                              f"(xbr - xtl = {xbr - xtl:.6g}, ybr - ytl = {ybr - ytl:.6g})",
                              "xbr must exceed xtl and ybr exceed ytl; redraw the box")
        theta = float(normalize_angle(math.radians(rot)))
        return np.array([(xtl + xbr) / 2, (ytl + ybr) / 2, xbr - xtl, ybr - ytl, theta])
    pts = [p for p in el.attrib.get("points", "").split(";") if p.strip()]
    if len(pts) != 4:
        raise FormatError(path, el.line, f"<{el.tag}> has {len(pts)} points; an oriented box needs 4",
                          "draw a rotated rectangle or a 4-point polygon, or delete the shape")
    xy = [parse_floats(p.split(","), path, el.line, f"<{el.tag}> point") for p in pts]
    if any(len(p) != 2 for p in xy):
        raise FormatError(path, el.line, f"<{el.tag}> points must be `x,y;x,y;...`")
    return corners_to_obb(np.array(xy).reshape(1, 4, 2))[0]


def _resolve_image(root: Path, name: str) -> Path | None:
    for cand in (root / IMAGES / name, root / name):
        if cand.is_file():
            return cand
    return None


def read(path, classes=None, check_images: bool = True) -> Dataset:
    """Read a CVAT for images 1.1 export: ``annotations.xml`` or the folder holding it.

    :param classes: class table override (the task's ``<labels>`` otherwise).
    :param check_images: when False, images need not exist (sizes come from the XML); their
        paths are then ``images/<name>``.
    """
    path = Path(path)
    if path.is_dir():
        xmls = [path / XML_FILE] if (path / XML_FILE).is_file() else sorted(path.glob("*.xml"))
        if len(xmls) != 1:
            raise FormatError(path, None, f"expected one {XML_FILE} here, found {len(xmls)} XML files",
                              "point at the XML file itself")
        path = xmls[0]
    if not path.is_file():
        raise FormatError(path, None, "no such file", "check the path")
    root = path.parent
    doc = parse_xml(path)
    if doc.tag != "annotations":
        raise FormatError(path, doc.line, f"root element is <{doc.tag}>, not <annotations>",
                          "export the task as CVAT for images 1.1")
    track = next(doc.iter("track"), None)
    if track is not None:
        raise FormatError(path, track.line, "this is CVAT for video (<track> elements)",
                          "export the task as CVAT for images 1.1")
    meta = doc.find("meta")
    format_names = None
    task_name = None
    if meta is not None:
        names = [clean_name(lab.find("name").text.strip()) for lab in meta.iter("label")
                 if lab.find("name") is not None]
        format_names = names or None
        task = next(meta.iter("task"), None) or next(meta.iter("project"), None)
        if task is not None and task.find("name") is not None:
            task_name = clean_name(task.find("name").text.strip()) or None
    default_scene = task_name or path.stem
    scenes: dict[str, RawScene] = {}
    images = sorted(enumerate(doc.iter("image")),
                    key=lambda t: (_int(t[1].attrib.get("id"), t[0]), t[0]))
    for _, im in images:
        name = im.attrib.get("name")
        if not name:
            raise FormatError(path, im.line, "<image> has no name", "export again from CVAT")
        try:
            width, height = int(im.attrib["width"]), int(im.attrib["height"])
        except (KeyError, ValueError):
            raise FormatError(path, im.line, f"<image {name!r}> needs integer width and height",
                              "export again as CVAT for images 1.1") from None
        if width <= 0 or height <= 0:
            raise FormatError(path, im.line, f"<image {name!r}> size {width}x{height} is not positive")
        check_relative(name, path, im.line, "<image> name")
        image = _resolve_image(root, name)
        if image is not None and check_images:
            size = image_size(image)
            if size is None:
                raise FormatError(path, im.line, f"image {name!r} ({image}) is not a readable image",
                                  "restore the image")
            if size != (width, height):
                raise FormatError(path, im.line, f"<image {name!r}> says {width}x{height} but the "
                                  f"file is {size[0]}x{size[1]}", "export the task again")
        if image is None:
            if check_images:
                raise FormatError(path, im.line, f"image {name!r} is missing (looked in "
                                  f"{root / IMAGES} and {root})",
                                  "export the task with images, copy them beside the XML, "
                                  "or read with check_images=False")
            rel = f"{IMAGES}/{name}"
        else:
            rel = image.relative_to(root).as_posix()
        parts = Path(name).parts
        scene = clean_name(parts[0]) if len(parts) > 1 else default_scene
        names, boxes, vis, lines = [], [], [], []
        for shape in im.children:
            if shape.tag in ("box", "polygon", "points"):
                label = shape.attrib.get("label")
                if not label:
                    raise FormatError(path, shape.line, f"<{shape.tag}> has no label")
                boxes.append(_shape_obb(shape, path))
                names.append(clean_name(label))
                vis.append(_visibility(shape, path))
                lines.append(shape.line)
            elif shape.tag in _SKIPPED:
                warnings.warn(f"{path}:{shape.line}: <{shape.tag}> is not an oriented box; skipped",
                              stacklevel=2)
        obb = np.array(boxes, dtype=np.float64).reshape(-1, 5)
        check_boxes(obb, path, lines)
        scenes.setdefault(scene, RawScene(scene)).frames.append(
            RawFrame(rel, width, height, path, names, obb, np.array(vis), lines))
    return finish(scenes.values(), root, default_scene, classes, format_names, read_sidecar(root))


def _int(text, default: int) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        return default


def document(dataset: Dataset, image_names: list[list[str]], scene_folders: bool = True) -> str:
    """The CVAT for images 1.1 XML of ``dataset``; ``image_names[s][i]`` names frame i of scene s,
    as ``<scene>/<name>`` (``scene_folders``), or as ``<name>`` alone: the annotations of a CVAT
    task made from one scene's images folder (:mod:`loop_core.labeling.review`)."""
    total = sum(len(s) for s in dataset.scenes)
    out = ['<?xml version="1.0" encoding="utf-8"?>', "<annotations>", "  <version>1.1</version>",
           "  <meta>", "    <task>", f"      <name>{escape(dataset.name)}</name>",
           f"      <size>{total}</size>", "      <mode>annotation</mode>", "      <labels>"]
    for c in dataset.classes:
        out += ["        <label>", f"          <name>{escape(c.name)}</name>",
                "          <type>rectangle</type>", "          <attributes>",
                "            <attribute>", f"              <name>{VIS_ATTRIBUTE}</name>",
                "              <mutable>True</mutable>", "              <input_type>text</input_type>",
                "              <default_value>1</default_value>", "              <values></values>",
                "            </attribute>", "          </attributes>", "        </label>"]
    out += ["      </labels>", "    </task>", "  </meta>"]
    image_id = 0
    for s, names in zip(dataset.scenes, image_names):
        for f, name in zip(s.frames, names):
            shown = f"{s.name}/{name}" if scene_folders else name
            out.append(f"  <image id=\"{image_id}\" name={quoteattr(shown)} "
                       f"width=\"{int(f.width)}\" height=\"{int(f.height)}\">")
            for (cx, cy, w, h, theta), c, vis in zip(f.obb, f.cls, f.visibility):
                rot = math.degrees(float(normalize_angle(theta)))
                rot = 0.0 if rot >= 360.0 else rot
                out.append(
                    f"    <box label={quoteattr(dataset.classes[int(c)].name)} source=\"manual\" "
                    f"occluded=\"{int(vis < 1.0)}\" xtl=\"{fmt(cx - w / 2)}\" ytl=\"{fmt(cy - h / 2)}\" "
                    f"xbr=\"{fmt(cx + w / 2)}\" ybr=\"{fmt(cy + h / 2)}\" rotation=\"{fmt(rot)}\" "
                    f"z_order=\"0\">")
                out.append(f"      <attribute name=\"{VIS_ATTRIBUTE}\">{fmt(vis)}</attribute>")
                out.append("    </box>")
            out.append("  </image>")
            image_id += 1
    out.append("</annotations>")
    return "\n".join(out) + "\n"


def write(dataset: Dataset, path, copy_images: bool = True) -> Path:
    """Write ``dataset`` as CVAT for images 1.1: ``annotations.xml`` + ``images/<scene>/<file>``.

    ``path`` is a folder, or an ``.xml`` file name (images then go beside it). Import the XML
    into a CVAT task whose images are named ``<scene>/<file>``, or keep it as LOOP's export.
    Returns the XML path.
    """
    path = Path(path)
    xml_path = path if path.suffix == ".xml" else path / XML_FILE
    root = xml_path.parent
    check_writable(dataset)
    plan = WritePlan(root)
    all_names = []
    for s in dataset.scenes:
        names = unique_names(s.frames)
        all_names.append(names)
        if copy_images:
            for f, name in zip(s.frames, names):
                plan.copy(root / IMAGES / s.name / name, dataset.image_path(f))
    plan.text(xml_path, document(dataset, all_names))
    plan.meta(root / SIDECAR_FILE, sidecar_text(dataset))
    plan.commit(f"writing {NAME}")
    return xml_path
