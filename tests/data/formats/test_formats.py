"""Foreign dataset formats and what the formats share (loop_core.data.formats): round trips,
conventions against hand-computed cases, bad input (paths that leave the folder, undecodable text,
duplicates, quiet coercions), the YOLO-OBB export against Ultralytics' label rule, atomic
writes."""

from __future__ import annotations

import math
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from loop_core.data import ClassInfo, Dataset, Frame, Scene
from loop_core.data.errors import FormatError
from loop_core.data.formats import (CORE_FORMATS, _common, cvat, dota, get_format, load_labels,
                                    loop_original, native, sniff_format, yolo_obb)
from loop_core.data.formats._common import load_class_file
from loop_core.geometry import angle_difference, corners_to_obb, iou_matrix, obb_to_corners
from loop_core.kit.testing import make_toy_dataset

SAMPLES = Path(__file__).resolve().parent / "samples"
FOREIGN = ["loop_original", "dota", "yolo_obb", "cvat"]
ALL = ["native"] + FOREIGN


def write_image(path: Path, width: int, height: int, bgr=(90, 120, 150)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.zeros((height, width, 3), np.uint8)
    img[:] = bgr
    assert cv2.imwrite(str(path), img)


def assert_same(a: Dataset, b: Dataset, visibility: bool = True, meta: bool = True) -> None:
    """Same classes, scenes, frame sizes, classes and boxes (1e-6 px / rad, angles circular)."""
    assert a.class_names == b.class_names
    assert np.allclose(a.ratios, b.ratios)
    assert a.symmetry == b.symmetry and a.textured == b.textured
    assert [s.name for s in a.scenes] == [s.name for s in b.scenes]
    if meta:
        assert [s.meta for s in a.scenes] == [s.meta for s in b.scenes]
    for sa, sb in zip(a.scenes, b.scenes):
        assert len(sa) == len(sb)
        for fa, fb in zip(sa.frames, sb.frames):
            assert (fa.width, fa.height) == (fb.width, fb.height)
            assert np.array_equal(fa.cls, fb.cls)
            assert np.allclose(fa.obb[:, :4], fb.obb[:, :4], atol=1e-6, rtol=0)
            assert (angle_difference(fa.obb[:, 4], fb.obb[:, 4]) < 1e-6).all()
            if visibility:
                assert np.allclose(fa.visibility, fb.visibility)
            img_a = cv2.imread(str(a.image_path(fa)))
            img_b = cv2.imread(str(b.image_path(fb)))
            assert img_b is not None and np.array_equal(img_a, img_b)


def as_yolo_sees(ds: Dataset) -> Dataset:
    """``ds`` as YOLO-OBB holds it: boxes crossing the image border clipped to the image (the
    writer's rule, Ultralytics rejects values outside [0, 1]), boxes with no area inside dropped."""
    from loop_core.geometry import corners_to_obb

    scenes = []
    for s in ds.scenes:
        frames = []
        for f in s.frames:
            keep, boxes = [], []
            for i, box in enumerate(f.obb):
                c = yolo_obb.clipped_corners(box, f.width, f.height)
                if c is not None:
                    keep.append(i)
                    boxes.append(corners_to_obb(c[None])[0])
            frames.append(Frame(f.image, f.width, f.height, np.array(boxes).reshape(-1, 5),
                                f.cls[keep], f.visibility[keep]))
        scenes.append(Scene(s.name, frames, dict(s.meta)))
    return Dataset(ds.classes, scenes, ds.root, ds.name)


# -- registry and round trips -------------------------------------------------------------------

def test_registry_names_the_five_core_formats():
    assert list(CORE_FORMATS) == ALL
    for name, fmt in CORE_FORMATS.items():
        assert fmt.name == name and callable(fmt.read) and callable(fmt.write) and fmt.description
    assert get_format("dota") is CORE_FORMATS["dota"]


def test_unknown_format_name_lists_the_choices():
    with pytest.raises(ValueError, match="choose one of: .*native.*cvat"):
        get_format("coco_rotated_nonexistent")


@pytest.mark.parametrize("name", ALL)
def test_round_trip(toy, tmp_path, name):
    fmt = CORE_FORMATS[name]
    out = tmp_path / name
    fmt.write(toy, out)
    back = fmt.read(out)
    # only native and CVAT hold a per-box visibility
    assert_same(as_yolo_sees(toy) if name == "yolo_obb" else toy, back,
                visibility=name in ("native", "cvat"))
    assert sniff_format(out) == name


def test_dota_difficult_carries_the_visibility_threshold(toy, tmp_path):
    dota.write(toy, tmp_path / "d")
    back = dota.read(tmp_path / "d")
    for (_, fa), (_, fb) in zip(toy.frames(), back.frames()):
        assert np.array_equal(fa.visibility >= 0.5, fb.visibility >= 0.5)


def test_chain_through_every_format_keeps_boxes_and_headings(toy, tmp_path):
    current = toy
    for i, name in enumerate(FOREIGN + ["native"]):
        out = tmp_path / f"{i}_{name}"
        CORE_FORMATS[name].write(current, out)
        current = CORE_FORMATS[name].read(out)
    assert_same(as_yolo_sees(toy), current, visibility=False)  # YOLO-OBB clips at the border


@pytest.mark.parametrize("name", FOREIGN)
def test_heading_survives_half_turn(tmp_path, name):
    """Two boxes that differ only by a half turn stay different after a round trip."""
    write_image(tmp_path / "src" / "a.png", 100, 80)
    obb = np.array([[40.0, 30.0, 30.0, 10.0, math.radians(20)],
                    [40.0, 50.0, 30.0, 10.0, math.radians(200)]])
    ds = Dataset([ClassInfo("part", 3.0)], [Scene("s", [Frame("a.png", 100, 80, obb, [0, 0])])],
                 tmp_path / "src")
    CORE_FORMATS[name].write(ds, tmp_path / name)
    back = CORE_FORMATS[name].read(tmp_path / name)
    theta = back.scenes[0].frames[0].obb[:, 4]
    assert np.allclose(np.degrees(theta), [20.0, 200.0], atol=1e-6)


@pytest.mark.parametrize("name", FOREIGN)
def test_without_sidecar_names_survive_and_ratios_are_measured(toy, tmp_path, name):
    out = tmp_path / name
    CORE_FORMATS[name].write(toy, out)
    (out / _common.SIDECAR_FILE).unlink()
    back = CORE_FORMATS[name].read(out)
    if name == "dota":  # no class table in DOTA itself: names met in the labels, sorted
        assert back.class_names == sorted(toy.class_names)
    else:
        assert back.class_names == toy.class_names
    assert back.symmetry == [1] * back.num_classes
    ratios = dict(zip(back.class_names, back.ratios))
    if name == "loop_original":  # models_ratios.txt holds them
        assert ratios == pytest.approx(dict(zip(toy.class_names, toy.ratios)))
    else:  # measured: the median w/h of each class's boxes
        glue = np.concatenate([f.obb[f.cls == 0] for _, f in toy.frames()])
        assert ratios["glue"] == pytest.approx(np.median(glue[:, 2] / glue[:, 3]))


@pytest.mark.parametrize("name", FOREIGN)
def test_classes_argument_reorders_the_table(toy, tmp_path, name):
    out = tmp_path / name
    CORE_FORMATS[name].write(toy, out)
    table = [ClassInfo("nut", 1.0, 0), ClassInfo("glue", 2.5, 1, True), ClassInfo("clip", 1.0, 4),
             ClassInfo("unused", 2.0)]
    back = CORE_FORMATS[name].read(out, classes=table)
    assert back.class_names == ["nut", "glue", "clip", "unused"]
    for (_, fa), (_, fb) in zip(toy.frames(), back.frames()):
        assert [toy.class_names[c] for c in fa.cls] == [back.class_names[c] for c in fb.cls]


@pytest.mark.parametrize("name", FOREIGN)
def test_classes_argument_missing_a_class_is_an_error_at_its_line(toy, tmp_path, name):
    out = tmp_path / name
    CORE_FORMATS[name].write(toy, out)
    with pytest.raises(FormatError, match="unknown class") as err:
        CORE_FORMATS[name].read(out, classes=["glue", "clip"])
    assert err.value.line is not None and err.value.line >= 1
    assert err.value.path.is_file()


# -- CVAT: the rotation convention against hand-computed corners -----------------------------------

def _cvat_fixture(tmp_path) -> Path:
    shutil.copy(SAMPLES / "cvat_rotated.xml", tmp_path / "annotations.xml")
    for i in range(2):
        write_image(tmp_path / "images" / f"frame_{i:06d}.jpg", 80, 60)
    return tmp_path / "annotations.xml"


def _cvat_corners(xtl, ytl, xbr, ybr, rotation_deg):
    """CVAT's rule: rotate TL, TR, BR, BL about the centre by ``rotation`` clockwise on screen."""
    cx, cy = (xtl + xbr) / 2, (ytl + ybr) / 2
    a = math.radians(rotation_deg)
    pts = [(xtl, ytl), (xbr, ytl), (xbr, ybr), (xtl, ybr)]
    return np.array([(cx + math.cos(a) * (x - cx) - math.sin(a) * (y - cy),
                      cy + math.sin(a) * (x - cx) + math.cos(a) * (y - cy)) for x, y in pts])


def test_cvat_rotation_convention(tmp_path):
    with pytest.warns(UserWarning, match=r"annotations.xml:\d+: <polyline>"):
        ds = cvat.read(_cvat_fixture(tmp_path))
    assert ds.class_names == ["red_box", "glue"]  # spaces become underscores
    assert [s.name for s in ds.scenes] == ["first_frame"]  # the task name
    frame, empty = ds.scenes[0].frames
    assert (frame.width, frame.height) == (80, 60) and len(empty) == 0
    assert frame.image == "images/frame_000000.jpg"
    assert frame.cls.tolist() == [0, 1, 1, 1]
    # rotation 90: a 40 x 20 box centred at (30, 30), heading straight down the image (+y)
    assert np.allclose(frame.obb[0], [30, 30, 40, 20, math.pi / 2])
    corners = obb_to_corners(frame.obb)
    assert np.allclose(corners[0], _cvat_corners(10, 20, 50, 40, 90))
    assert np.allclose(corners[0][0], [40, 10])  # the top-left corner turned to the top-right
    assert np.allclose(corners[1], _cvat_corners(30, 10, 60, 20, 30))
    assert np.allclose(frame.obb[1, 4], math.radians(30))
    assert np.allclose(frame.obb[2], [15.5, 49.25, 20, 10, 0])  # no rotation attribute
    assert frame.visibility.tolist() == [1.0, 0.75, 1.0, 1.0]
    # polygon: first edge (60,30) -> (70,40) is the heading, 45 degrees clockwise on screen
    assert np.allclose(frame.obb[3], [62.5, 37.5, math.sqrt(200), math.sqrt(50), math.pi / 4])


def test_cvat_writes_what_cvat_draws(tmp_path):
    write_image(tmp_path / "a.png", 80, 60)
    obb = np.array([[30.0, 30.0, 40.0, 20.0, math.radians(250.0)]])
    ds = Dataset([ClassInfo("part", 2.0)], [Scene("s", [Frame("a.png", 80, 60, obb, [0])])],
                 tmp_path)
    xml = cvat.write(ds, tmp_path / "out")
    doc = cvat.parse_xml(xml)
    box = next(doc.iter("box"))
    vals = {k: float(box.attrib[k]) for k in ("xtl", "ytl", "xbr", "ybr", "rotation")}
    assert vals == pytest.approx({"xtl": 10, "ytl": 20, "xbr": 50, "ybr": 40, "rotation": 250})
    assert np.allclose(_cvat_corners(10, 20, 50, 40, 250), obb_to_corners(obb)[0])
    assert next(doc.iter("image")).attrib["name"] == "s/a.png"


def test_cvat_without_images(tmp_path):
    shutil.copy(SAMPLES / "cvat_rotated.xml", tmp_path / "annotations.xml")
    with pytest.raises(FormatError, match="image 'frame_000000.jpg' is missing") as err:
        cvat.read(tmp_path)
    assert err.value.line == 27
    with pytest.warns(UserWarning):
        ds = cvat.read(tmp_path, check_images=False)
    assert ds.scenes[0].frames[0].image == "images/frame_000000.jpg"


def test_cvat_for_video_is_refused(tmp_path):
    (tmp_path / "a.xml").write_text('<annotations><version>1.1</version>\n'
                                    '<track id="0" label="glue"></track></annotations>')
    with pytest.raises(FormatError, match="CVAT for video") as err:
        cvat.read(tmp_path / "a.xml")
    assert err.value.line == 2


# -- fixtures in the other formats -------------------------------------------------------------

def _loop_original_fixture(tmp_path) -> Path:
    root = tmp_path / "loop"
    shutil.copytree(SAMPLES / "loop_original", root)
    for i in range(3):
        write_image(root / "scan_01" / "images" / f"{i:07d}.jpg", 640, 480)
    return root


def test_loop_original_reads_the_published_example(tmp_path):
    ds = loop_original.read(_loop_original_fixture(tmp_path))
    assert ds.class_names == ["component_0", "component_1"]  # id -1 ignored, as the original did
    assert np.allclose(ds.ratios, [61 / 55, 1.5])
    scene = ds.scene("scan_01")
    assert len(scene) == 3 and len(scene.frames[2]) == 0
    f0 = scene.frames[0]
    assert f0.image == "scan_01/images/0000000.jpg" and (f0.width, f0.height) == (640, 480)
    # first instance: p0 = (369, 153), p1 = (310, 136): the heading points left and up
    p0, p1, p3 = np.array([369, 153.0]), np.array([310, 136.0]), np.array([384, 100.0])
    cx, cy, w, h, theta = f0.obb[0]
    assert np.allclose([cx, cy], np.mean([[369, 153], [310, 136], [325, 83], [384, 100]], axis=0))
    assert w == pytest.approx(np.linalg.norm(p1 - p0), rel=0.01)
    assert h == pytest.approx(np.linalg.norm(p3 - p0), rel=0.01)
    assert theta == pytest.approx(math.atan2(-17, -59) + 2 * math.pi, abs=0.01)
    assert scene.frames[1].cls.tolist() == [1]  # the 10th field (score) is accepted


def test_loop_original_moved_absolute_paths(tmp_path):
    root = _loop_original_fixture(tmp_path)
    text = (root / "scan_01.txt").read_text().replace("scan_01/images", "/gone/machine/scan_01/images")
    (root / "scan_01.txt").write_text(text)
    ds = loop_original.read(root)
    assert ds.image_path(ds.scenes[0].frames[0]).is_file()


def test_dota_fixture_with_header_and_class_file(tmp_path):
    root = tmp_path / "dota"
    shutil.copytree(SAMPLES / "dota", root)
    write_image(root / "images" / "P0001.png", 100, 100)
    ds = dota.read(root, classes=root / "classes.txt")
    assert ds.class_names == ["plane", "small-vehicle", "ship"]
    f = ds.scenes[0].frames[0]
    assert ds.scenes[0].name == "dota" and (f.width, f.height) == (100, 100)
    assert f.cls.tolist() == [1, 0]
    assert np.allclose(f.obb[0], [40, 20, 40, 20, 0])
    assert np.allclose(f.obb[1], [60, 70, 40, 20, math.pi / 2])  # first edge points down
    assert f.visibility.tolist() == [1.0, 0.0]  # difficult 1
    one = dota.read(root / "labelTxt" / "P0001.txt", classes=root / "classes.txt")
    assert np.allclose(one.scenes[0].frames[0].obb, f.obb)


def test_yolo_fixture_from_ultralytics_docs(tmp_path):
    root = tmp_path / "yolo"
    shutil.copytree(SAMPLES / "yolo_obb", root)
    write_image(root / "images" / "train" / "img0.jpg", 200, 100)
    write_image(root / "images" / "train" / "img1.jpg", 200, 100)  # no label file: no objects
    ds = yolo_obb.read(root)
    assert ds.class_names == ["plane", "storage_tank"]
    f0, f1 = ds.scenes[0].frames
    assert len(f1) == 0 and ds.scenes[0].meta == {"split": "train"}
    assert np.allclose(f0.obb[1], [100, 37.5, 100, 25, 0])
    assert np.allclose(f0.obb[0, :2], [0.7792510 * 200, 0.7481882 * 100], atol=1e-4)


# -- load_labels and sniffing ------------------------------------------------------------------

def test_load_labels_sniffs_single_files(toy, tmp_path):
    paths = {}
    for name in ALL:
        CORE_FORMATS[name].write(toy, tmp_path / name)
    paths["native"] = tmp_path / "native" / native.labels_path("toy_01")
    paths["loop_original"] = tmp_path / "loop_original" / "toy_01.txt"
    paths["dota"] = tmp_path / "dota" / "toy_01" / "labelTxt" / "000001.txt"
    paths["yolo_obb"] = tmp_path / "yolo_obb" / "labels" / "toy_01" / "000001.txt"
    paths["cvat"] = tmp_path / "cvat" / "annotations.xml"
    expected = toy.scene("toy_01")
    for name, p in paths.items():
        if name == "yolo_obb":
            expected = as_yolo_sees(toy).scene("toy_01")
        assert sniff_format(p) == name
        ds = load_labels(p)
        frames = [f for s in ds.scenes if s.name == "toy_01" for f in s.frames]
        if name in ("dota", "yolo_obb"):  # one label file is one frame
            assert len(frames) == 1
            assert np.allclose(frames[0].obb[:, :4], expected.frames[1].obb[:, :4])
        else:
            assert len(frames) == len(expected)
        assert ds.class_names == toy.class_names


def test_load_labels_against_a_class_table(toy, tmp_path):
    cvat.write(toy, tmp_path / "c")
    table = [ClassInfo("clip", 1.0, 4), ClassInfo("glue", 2.5), ClassInfo("nut", 1.0, 0)]
    ds = load_labels(tmp_path / "c" / "annotations.xml", classes=table)
    assert ds.class_names == ["clip", "glue", "nut"]
    ds2 = load_labels(tmp_path / "c", format="cvat", classes=toy)
    assert ds2.class_names == toy.class_names


def test_sniff_refuses_what_it_cannot_tell(tmp_path):
    (tmp_path / "notes.md").write_text("hello")
    with pytest.raises(FormatError, match="pass format="):
        sniff_format(tmp_path)
    with pytest.raises(FormatError, match="no such file"):
        sniff_format(tmp_path / "missing")


# -- bad input: every error names the file, the line and a fix -------------------------------------

def _written(toy, tmp_path, name) -> Path:
    out = tmp_path / name
    CORE_FORMATS[name].write(toy, out)
    return out


def _label_file(out: Path, name: str) -> Path:
    return {"loop_original": out / "toy_00.txt",
            "dota": out / "toy_00" / "labelTxt" / "000001.txt",
            "yolo_obb": out / "labels" / "toy_00" / "000001.txt",
            "cvat": out / "annotations.xml"}[name]


def _edit_line(path: Path, lineno: int, fn) -> None:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = fn(lines[lineno - 1])
    path.write_text("\n".join(lines) + "\n")


def _first_box_line(path: Path, name: str) -> int:
    lines = path.read_text().splitlines()
    if name == "cvat":
        return next(i for i, s in enumerate(lines, 1) if "<box " in s)
    return 2 if name != "loop_original" else 1


def _instance(s: str, fn) -> str:
    """Apply ``fn`` to the comma fields of the first instance of an original-LOOP row."""
    tokens = s.split(" ")
    tokens[1] = ",".join(fn(tokens[1].split(",")))
    return " ".join(tokens)


def _attr(s: str, key: str, value: str) -> str:
    return re.sub(rf'\b{key}="[^"]*"', f'{key}="{value}"', s, count=1)


BAD_EDITS = {
    # format -> case -> (edit of the first box's line, expected message)
    "loop_original": {
        "malformed": (lambda s: s + " 1,2,3", "comma-separated fields"),
        "unknown_class": (lambda s: _instance(s, lambda f: ["9"] + f[1:]), "unknown class id 9"),
        "nan": (lambda s: _instance(s, lambda f: f[:1] + ["nan"] + f[2:]), "NaN"),
        "zero_size": (lambda s: _instance(s, lambda f: f[:1] + ["5"] * 8), "zero or negative size"),
    },
    "dota": {
        "malformed": (lambda s: s + " extra", "10 fields"),
        "unknown_class": (lambda s: " ".join(s.split()[:8] + ["zebra", "0"]), "unknown class 'zebra'"),
        "nan": (lambda s: "nan " + " ".join(s.split()[1:]), "NaN"),
        "zero_size": (lambda s: " ".join(["5"] * 8 + s.split()[8:]), "zero or negative size"),
    },
    "yolo_obb": {
        "malformed": (lambda s: s + " 0.5", "9 fields"),
        "unknown_class": (lambda s: "7 " + " ".join(s.split()[1:]), "unknown class id 7"),
        "nan": (lambda s: s.split()[0] + " nan " + " ".join(s.split()[2:]), "NaN"),
        "zero_size": (lambda s: s.split()[0] + " 0.5" * 8, "zero or negative size"),
    },
    "cvat": {
        "malformed": (lambda s: _attr(s, "xtl", "1.5.2"), "is not a number"),
        "unknown_class": (lambda s: _attr(s, "label", "zebra"), "unknown class 'zebra'"),
        "nan": (lambda s: _attr(s, "ytl", "nan"), "NaN"),
        "zero_size": (lambda s: _attr(s, "xbr", "-1"), "zero or negative size"),
    },
}


@pytest.mark.parametrize("name", FOREIGN)
@pytest.mark.parametrize("case", ["malformed", "unknown_class", "nan", "zero_size"])
def test_bad_line_is_named(toy, tmp_path, name, case):
    out = _written(toy, tmp_path, name)
    path = _label_file(out, name)
    lineno = _first_box_line(path, name)
    edit, message = BAD_EDITS[name][case]
    _edit_line(path, lineno, edit)
    with pytest.raises(FormatError, match=message) as err:
        CORE_FORMATS[name].read(out)
    assert err.value.path == path
    assert err.value.line == lineno
    assert err.value.fix
    assert f"{path}:{lineno}" in str(err.value)


@pytest.mark.parametrize("name", FOREIGN)
def test_missing_image_is_named(toy, tmp_path, name):
    out = _written(toy, tmp_path, name)
    image = {"loop_original": out / "toy_00" / "images" / "0000001.png",
             "dota": out / "toy_00" / "images" / "000001.png",
             "yolo_obb": out / "images" / "toy_00" / "000001.png",
             "cvat": out / "images" / "toy_00" / "000001.png"}[name]
    image.unlink()
    with pytest.raises(FormatError, match="(missing|no image)") as err:
        CORE_FORMATS[name].read(out)
    label = _label_file(out, name)
    assert err.value.path == label and err.value.fix
    if name == "loop_original":  # the row of that frame
        assert err.value.line == 2
    elif name == "cvat":  # the <image> element of that frame
        lines = label.read_text().splitlines()
        assert err.value.line == next(i for i, s in enumerate(lines, 1) if 'name="toy_00/000001.png"' in s)
    else:  # a per-image label file: the whole file is the problem
        assert err.value.line is None


def _truncate(text: str, name: str) -> str:
    """Cut ``text`` inside its last box, as a write killed midway would (without LOOP's io)."""
    if name == "cvat":
        return text[: text.index("<box ", len(text) // 2) + 30]
    lines = text.splitlines()
    if name == "loop_original":
        last = lines[-1].split(" ")
        lines[-1] = " ".join(last[:-1] + [",".join(last[-1].split(",")[:5])])
    else:
        lines[-1] = " ".join(lines[-1].split()[:5])
    return "\n".join(lines)


@pytest.mark.parametrize("name", FOREIGN)
def test_truncated_file_is_named(toy, tmp_path, name):
    out = _written(toy, tmp_path, name)
    path = _label_file(out, name)
    cut = _truncate(path.read_text(), name)
    path.write_text(cut)
    with pytest.raises(FormatError, match="truncated") as err:
        CORE_FORMATS[name].read(out)
    assert err.value.path == path
    assert err.value.line == len(cut.splitlines())


def test_yolo_pixel_coordinates_are_caught(toy, tmp_path):
    out = _written(toy, tmp_path, "yolo_obb")
    path = _label_file(out, "yolo_obb")
    _edit_line(path, 1, lambda s: s.split()[0] + " 10 10 40 10 40 20 10 20")
    with pytest.raises(FormatError, match="not normalised") as err:
        yolo_obb.read(out)
    assert err.value.line == 1


def test_yolo_orphan_label_file(toy, tmp_path):
    out = _written(toy, tmp_path, "yolo_obb")
    (out / "labels" / "toy_00" / "999.txt").write_text("0 0.1 0.1 0.2 0.1 0.2 0.2 0.1 0.2\n")
    with pytest.raises(FormatError, match="no image 999"):
        yolo_obb.read(out)


def test_loop_original_needs_a_class_map(toy, tmp_path):
    out = _written(toy, tmp_path, "loop_original")
    (out / "class_map.txt").unlink()
    with pytest.raises(FormatError, match="class map missing"):
        loop_original.read(out)
    ds = loop_original.read(out, classes=toy)  # ids then index the given table
    assert ds.class_names == toy.class_names


def test_bad_class_file_is_named(tmp_path):
    p = tmp_path / "classes.txt"
    p.write_text("plane\nsmall vehicle\n")
    with pytest.raises(FormatError) as err:
        _common.load_class_file(p)
    assert err.value.line == 2


def test_bad_sidecar_is_named(toy, tmp_path):
    out = _written(toy, tmp_path, "dota")
    side = out / _common.SIDECAR_FILE
    side.write_text(side.read_text().replace("ratio: 2.5", "ratio: -2.5"))
    with pytest.raises(FormatError, match="glue") as err:
        dota.read(out)
    assert err.value.path == side and err.value.line == 7


# -- writes are atomic ------------------------------------------------------------------------

@pytest.mark.parametrize("name", FOREIGN)
def test_failing_write_leaves_the_old_export_intact(toy, tmp_path, monkeypatch, name):
    out = _written(toy, tmp_path, name)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    changed = make_toy_dataset(tmp_path / "other", scenes=2, frames=3, seed=5)
    module = CORE_FORMATS[name].module
    calls = {"n": 0}
    real = module.fmt

    def failing_fmt(v):  # fail midway through formatting the second frame's labels
        calls["n"] += 1
        if calls["n"] > 40:
            raise RuntimeError("disk on fire")
        return real(v)

    monkeypatch.setattr(module, "fmt", failing_fmt)
    with pytest.raises(RuntimeError, match="disk on fire"):
        CORE_FORMATS[name].write(changed, out)
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # every file intact, no temporary left behind


def test_failing_commit_keeps_each_file_whole(toy, tmp_path, monkeypatch):
    out = _written(toy, tmp_path, "dota")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    changed = make_toy_dataset(tmp_path / "other", scenes=2, frames=3, seed=5)
    real = _common.atomic_write_text
    calls = {"n": 0}

    def failing(path, text):
        calls["n"] += 1
        if calls["n"] == 3:  # the third label file dies halfway through its write
            from loop_core.io import atomic_open

            with atomic_open(path, "w") as fh:
                fh.write(text[: len(text) // 2])
                raise OSError("no space left on device")
        real(path, text)

    monkeypatch.setattr(_common, "atomic_write_text", failing)
    with pytest.raises(OSError, match="no space"):
        dota.write(changed, out)
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert set(after) == set(before)  # no temporary files left
    third = out / "toy_00" / "labelTxt" / "000002.txt"
    assert after[third] == before[third]  # the file being written is the old one, whole
    first = out / "toy_00" / "labelTxt" / "000000.txt"
    assert after[first] == dota.label_text(changed.scenes[0].frames[0], changed.class_names).encode()
    assert after[out / "loop.yaml"] == before[out / "loop.yaml"]  # metadata goes last


def test_write_refuses_bad_boxes_before_touching_disk(toy, tmp_path):
    out = _written(toy, tmp_path, "cvat")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    toy.scenes[1].frames[2].obb[0, 2] = np.nan
    with pytest.raises(ValueError, match="toy_01.*frame 2.*NaN"):
        cvat.write(toy, out)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_missing_source_image_writes_nothing(toy, tmp_path):
    toy.image_path(toy.scenes[1].frames[0]).unlink()
    with pytest.raises(FileNotFoundError, match="nothing was written"):
        yolo_obb.write(toy, tmp_path / "y")
    assert not (tmp_path / "y").exists() or not any((tmp_path / "y").rglob("*.txt"))


def test_stray_text_files_are_told_apart(tmp_path):
    (tmp_path / "a.txt").write_text("20 10 60 10 60 30 20 30 plane\n")  # DOTA without difficult
    (tmp_path / "b.txt").write_text("1 0.1 0.1 0.2 0.1 0.2 0.2 0.1 0.2\n")  # YOLO-OBB
    (tmp_path / "c.txt").write_text("gsd:0.1\n20 10 60 10 60 30 20 30 plane 1\n")
    assert [sniff_format(tmp_path / n) for n in ("a.txt", "b.txt", "c.txt")] == [
        "dota", "yolo_obb", "dota"]


def test_class_files_of_every_kind(tmp_path):
    (tmp_path / "names.json").write_text('{"1": "clip", "0": "glue"}')
    (tmp_path / "data.yaml").write_text("names: [glue, red clip]\n")
    (tmp_path / "loop.yaml").write_text("classes:\n- {name: glue, ratio: 2.5, symmetry: 2}\n- nut\n")
    assert _common.load_class_file(tmp_path / "names.json") == ["glue", "clip"]
    assert _common.load_class_file(tmp_path / "data.yaml") == ["glue", "red_clip"]
    glue, nut = _common.load_class_file(tmp_path / "loop.yaml")
    assert glue == ClassInfo("glue", 2.5, 2) and nut == "nut"
    (tmp_path / "gaps.json").write_text('{"0": "glue", "2": "clip"}')
    with pytest.raises(FormatError, match="not 0..K-1"):
        _common.load_class_file(tmp_path / "gaps.json")


def test_plugin_registry_serves_the_core_formats():
    from loop_core.plugins import dataset_formats

    formats = dataset_formats()
    assert all(formats[name] is CORE_FORMATS[name] for name in ALL)


def test_yolo_without_data_yaml_needs_classes(toy, tmp_path):
    out = _written(toy, tmp_path, "yolo_obb")
    (out / "data.yaml").unlink()
    with pytest.raises(FormatError, match="no data.yaml") as err:
        yolo_obb.read(out)
    assert err.value.path == out / "data.yaml"
    ds = yolo_obb.read(out, classes=toy)  # ids index the given table; sub-folders are scenes
    assert ds.class_names == toy.class_names and [s.name for s in ds.scenes] == ["toy_00", "toy_01"]
    assert_same(as_yolo_sees(toy), ds, visibility=False)


def test_load_labels_without_images_for_formats_that_hold_sizes(toy, tmp_path):
    cvat.write(toy, tmp_path / "c")
    native.write(toy, tmp_path / "n")
    shutil.rmtree(tmp_path / "c" / "images")
    shutil.rmtree(tmp_path / "n" / "scenes" / "toy_00" / "images")
    for p in (tmp_path / "c", tmp_path / "n"):
        with pytest.raises(FormatError, match="missing|does not exist"):
            load_labels(p)
        ds = load_labels(p, check_images=False)
        assert [len(s) for s in ds.scenes] == [3, 3]


@pytest.mark.parametrize("name", FOREIGN)
def test_edge_angles_and_border_boxes_round_trip(tmp_path, name):
    """Angles at the wrap, right angles, and a box half outside the image (corners < 0)."""
    write_image(tmp_path / "src" / "a.png", 120, 90)
    thetas = [0.0, 1e-12, math.pi / 2, math.pi, 2 * math.pi - 1e-9, math.radians(359.99)]
    obb = np.array([[20.0 + 15 * i, 45.0, 12.0, 5.0, t] for i, t in enumerate(thetas)]
                   + [[2.0, 3.0, 10.0, 8.0, 0.3]])
    ds = Dataset([ClassInfo("part", 2.4)],
                 [Scene("s", [Frame("a.png", 120, 90, obb, [0] * len(obb))])], tmp_path / "src")
    CORE_FORMATS[name].write(ds, tmp_path / name)
    back = CORE_FORMATS[name].read(tmp_path / name)
    assert_same(as_yolo_sees(ds) if name == "yolo_obb" else ds, back, visibility=False)
    assert ((back.scenes[0].frames[0].obb[:, 4] >= 0) & (back.scenes[0].frames[0].obb[:, 4] < 2 * math.pi)).all()


# -- nothing leaves its folder --------------------------------------------------------------------

def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


@pytest.mark.parametrize("name", FOREIGN + ["native"])
def test_writers_never_write_outside_their_folder(toy, tmp_path, name):
    evil = Dataset(toy.classes, [Scene("../../escaped", toy.scenes[0].frames)], toy.root)
    out = tmp_path / "deep" / "er" / "out"
    before = _files(tmp_path)
    with pytest.raises(ValueError, match="scene name"):
        CORE_FORMATS[name].write(evil, out)
    assert _files(tmp_path) == before  # nothing written, inside or out
    assert not (tmp_path / "escaped").exists() and not (tmp_path / "deep" / "escaped").exists()


def test_write_plan_refuses_paths_outside_its_root(tmp_path):
    from loop_core.data.formats._common import WritePlan

    plan = WritePlan(tmp_path / "out")
    plan.text(tmp_path / "out" / ".." / "x.txt", "no")
    with pytest.raises(ValueError, match="outside"):
        plan.commit()
    assert not (tmp_path / "x.txt").exists()


@pytest.mark.parametrize("bad", ["../../x.jpg", "/abs/x.jpg", "a/../../x.jpg"])
def test_cvat_refuses_image_names_that_leave_the_root(toy, tmp_path, bad):
    xml = cvat.write(toy, tmp_path / "c")
    text = xml.read_text()
    first = text.split('name="', 1)[1].split('"', 1)[0]
    xml.write_text(text.replace(f'name="{first}"', f'name="{bad}"', 1))
    with pytest.raises(FormatError, match="leaves the dataset folder") as err:
        cvat.read(xml)
    assert err.value.line is not None


def test_original_loop_refuses_parent_and_absolute_paths(toy, tmp_path):
    root = loop_original.write(toy, tmp_path / "o")
    scan = root / "toy_00.txt"
    rows = scan.read_text().splitlines()
    for bad in ("../x.png", "/nowhere/at/all/x.png"):
        scan.write_text("\n".join([bad + " " + rows[0].split(" ", 1)[1]] + rows[1:]) + "\n")
        with pytest.raises(FormatError, match="dataset folder") as err:
            loop_original.read(root)
        assert err.value.line == 1
    # the 2018 release's absolute paths still read when the file sits in the scene's images/
    name = rows[0].split(" ", 1)[0].rsplit("/", 1)[1]
    scan.write_text("\n".join([f"/home/someone/loop/toy_00/images/{name} "
                               + rows[0].split(" ", 1)[1]] + rows[1:]) + "\n")
    back = loop_original.read(root)
    assert back.scenes[0].frames[0].image == f"toy_00/images/{name}"


# -- undecodable text is a FormatError with file and line -----------------------------------------

LATIN1 = "name: caf\xe9\n".encode("latin-1")
UTF16 = "format: loop-native\n".encode("utf-16")
BINARY = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR"


@pytest.mark.parametrize("data", [LATIN1, UTF16, BINARY], ids=["latin1", "utf16", "binary"])
def test_undecodable_text_files_are_format_errors(toy, tmp_path, data):
    def check(call, path):
        with pytest.raises(FormatError) as err:
            call()
        assert err.value.path == path and "UTF-8" in str(err.value) or "binary" in str(err.value)
        assert err.value.line is not None

    # native dataset.yaml and labels.jsonl
    (toy.root / "dataset.yaml").write_bytes(data)
    check(lambda: native.read(toy.root), toy.root / "dataset.yaml")
    toy2 = make_toy_dataset(tmp_path / "n2", scenes=1, frames=2)
    labels = toy2.root / native.labels_path("toy_00")
    labels.write_bytes(labels.read_bytes() + data)
    check(lambda: native.read(toy2.root), labels)
    # sidecar loop.yaml, data.yaml, class_map.txt, models_ratios.txt, a class list
    out = yolo_obb.write(toy2, tmp_path / "y")
    for name in ("loop.yaml", "data.yaml"):
        keep = (out / name).read_bytes()
        (out / name).write_bytes(data)
        check(lambda: yolo_obb.read(out), out / name)
        (out / name).write_bytes(keep)
    orig = loop_original.write(toy2, tmp_path / "o")
    for name in ("class_map.txt", "models_ratios.txt", "toy_00.txt"):
        keep = (orig / name).read_bytes()
        (orig / name).write_bytes(data)
        check(lambda: loop_original.read(orig), orig / name)
        (orig / name).write_bytes(keep)
    classes = tmp_path / "classes.txt"
    classes.write_bytes(data)
    check(lambda: load_class_file(classes), classes)


# -- the YOLO-OBB export obeys Ultralytics' label rule --------------------------------------------

def ultralytics_rejects(label_file: Path, num_classes: int) -> str | None:
    """Ultralytics' ``verify_image_label`` rule for a detect/OBB label file, as its code states it
    (``ultralytics/data/utils.py``): rows of ``class`` + points, a segment's points reduced to
    their hull box ``xywh``; then ``points.max() <= 1``, ``lb.min() >= 0`` and class ids below
    ``nc``. This test holds the writer to the stricter rule the issue asks for: every written
    normalised value in ``[0, 1]``. Returns why the file would be dropped, or None."""
    rows = [r.split() for r in label_file.read_text().strip().splitlines() if r]
    if not rows:
        return None
    values = np.array(rows, dtype=np.float32)
    if values.shape[1] != 9:
        return f"{values.shape[1]} columns"
    if values.min() < 0 or values[:, 1:].max() > 1:
        return f"value outside [0, 1]: {values[(values < 0) | (values > 1)]}"
    xy = values[:, 1:].reshape(-1, 4, 2)
    lo, hi = xy.min(axis=1), xy.max(axis=1)
    xywh = np.concatenate([(lo + hi) / 2, hi - lo], axis=1)
    if xywh.max() > 1 or xywh.min() < 0:
        return "hull box outside [0, 1]"
    if values[:, 0].max() >= num_classes:
        return "class id"
    return None


def _border_dataset(root: Path) -> Dataset:
    w, h = 120, 90
    img = np.full((h, w, 3), 100, np.uint8)
    (root / "a").mkdir(parents=True)
    cv2.imwrite(str(root / "a" / "0.png"), img)
    boxes = [[2, 3, 20, 10, 0.3], [118, 45, 30, 12, math.radians(45)],    # left/top, right
             [60, 89, 40, 10, math.radians(170)], [0, 0, 16, 16, math.radians(30)],  # corner
             [-3, 45, 20, 10, math.radians(90)],                            # mostly outside
             [60, 45, 200, 20, 0.1],                                        # wider than the image
             [-50, -50, 10, 10, 0.0],                                       # wholly outside
             [60, 45, 20, 10, 1.0]]                                         # inside
    obb = np.array(boxes, float)
    return Dataset([ClassInfo("part", 2.0)],
                   [Scene("s", [Frame("a/0.png", w, h, obb, [0] * len(obb))])], root)


def test_yolo_obb_export_passes_ultralytics_label_check(tmp_path, toy):
    for ds, out in ((_border_dataset(tmp_path / "src"), tmp_path / "y1"), (toy, tmp_path / "y2")):
        yolo_obb.write(ds, out)
        files = list((out / "labels").rglob("*.txt"))
        assert files
        for f in files:
            assert ultralytics_rejects(f, ds.num_classes) is None, f


def test_yolo_obb_clips_the_polygon_not_the_coordinates(tmp_path):
    ds = _border_dataset(tmp_path / "src")
    frame = ds.scenes[0].frames[0]
    out = tmp_path / "y"
    yolo_obb.write(ds, out)
    rows = [r.split() for r in (out / "labels" / "s" / "0.txt").read_text().splitlines()]
    quads = np.array(rows, float)[:, 1:].reshape(-1, 4, 2) * [frame.width, frame.height]
    assert len(quads) == len(frame.obb) - 1  # the box wholly outside is not written
    image = np.array([[frame.width / 2, frame.height / 2, frame.width, frame.height, 0.0]])
    kept = [b for b in frame.obb if not (b[0] < -20 and b[1] < -20)]
    for box, quad in zip(kept, quads):
        # every written point lies inside the original box (clamping x or y alone leaves it)
        local = (quad - box[:2]) @ np.array([[math.cos(box[4]), -math.sin(box[4])],
                                             [math.sin(box[4]), math.cos(box[4])]])
        assert (np.abs(local) <= box[2:4] / 2 + 1e-6).all(), (box, quad)
        # and the quad covers most of the box's visible part (exact polygon areas)
        x, y = quad[:, 0], quad[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        iou = iou_matrix(box[None], image)[0, 0]
        visible = iou * (box[2] * box[3] + image[0, 2] * image[0, 3]) / (1 + iou)
        assert area <= visible + 1e-6 and area >= 0.75 * visible, (box, area, visible)
    inside = frame.obb[-1]
    assert np.allclose(corners_to_obb(quads[-1][None])[0, :4], inside[:4])  # exact inside


# -- nothing is accepted silently -----------------------------------------------------------------

@pytest.mark.parametrize("name", ["native", "loop_original", "cvat"])
def test_duplicate_frame_entries_are_refused(toy, tmp_path, name):
    out = tmp_path / name
    CORE_FORMATS[name].write(toy, out)
    if name == "native":
        path = out / native.labels_path("toy_00")
        lines = path.read_text().splitlines()
        path.write_text("\n".join(lines + [lines[0]]) + "\n")
    elif name == "loop_original":
        path = out / "toy_00.txt"
        lines = path.read_text().splitlines()
        path.write_text("\n".join(lines + [lines[1]]) + "\n")
    else:
        path = out / "annotations.xml"
        text = path.read_text()
        first = text[text.index("  <image "):text.index("</image>") + len("</image>")]
        path.write_text(text.replace("</annotations>", first + "\n</annotations>"))
    with pytest.raises(FormatError, match="listed twice"):
        CORE_FORMATS[name].read(out)


def test_yolo_images_sharing_a_name_are_refused(toy, tmp_path):
    out = yolo_obb.write(toy, tmp_path / "y")
    img = next((out / "images" / "toy_00").iterdir())
    cv2.imwrite(str(img.with_suffix(".jpg")), cv2.imread(str(img)))
    with pytest.raises(FormatError, match="share a name"):
        yolo_obb.read(out)


def test_classes_argument_mappings_are_not_coerced_either():
    from loop_core.data.formats._common import coerce_classes

    for row in ({"name": "a", "ratio": 1.0, "symmetry": 1.9},
                {"name": "a", "ratio": 1.0, "textured": "false"}):
        with pytest.raises(ValueError, match="symmetry|textured"):
            coerce_classes([row])
    assert coerce_classes([{"name": "a", "ratio": 2, "symmetry": 2}])[0] == ClassInfo("a", 2.0, 2)


def test_cvat_size_must_match_the_image(toy, tmp_path):
    xml = cvat.write(toy, tmp_path / "c")
    xml.write_text(xml.read_text().replace('width="64"', 'width="65"', 1))
    with pytest.raises(FormatError, match="65x48"):
        cvat.read(xml)
