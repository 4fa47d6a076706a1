"""Issue 17, items 2, 3, 8, 9: paths never leave the dataset, undecodable text is a FormatError,
the YOLO-OBB export passes Ultralytics' label rule, nothing is accepted silently."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from loop_core.codec import AngleCodec
from loop_core.data import ClassInfo, Dataset, Frame, Scene
from loop_core.data.errors import FormatError
from loop_core.data.formats import CORE_FORMATS, cvat, loop_original, native, yolo_obb
from loop_core.data.formats._common import load_class_file
from loop_core.data.toy import make_toy_dataset
from loop_core.geometry import (corners_to_obb, iou_matrix, normalize_angle, obb_to_aabb,
                                obb_to_corners, oiou_matrix, transform_obbs)

FOREIGN = ["loop_original", "dota", "yolo_obb", "cvat"]


@pytest.fixture
def toy(tmp_path) -> Dataset:
    return make_toy_dataset(tmp_path / "src", scenes=2, frames=3, size=(64, 48), instances=3)


def _edit_meta(root: Path, edit) -> None:
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    edit(meta)
    (root / "dataset.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))


def _edit_line(path: Path, index: int, edit) -> None:
    lines = path.read_text().splitlines()
    rec = json.loads(lines[index])
    edit(rec)
    lines[index] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


# -- item 2: nothing leaves its folder ---------------------------------------------------------

@pytest.mark.parametrize("bad", ["../../x", "..", "a/b", "/tmp/x"])
def test_native_refuses_a_scene_name_that_leaves_the_root(toy, bad):
    _edit_meta(toy.root, lambda m: m["scenes"][0].update({"name": bad}))
    with pytest.raises(FormatError, match="leave the dataset folder") as err:
        native.read(toy.root)
    assert err.value.path == toy.root / "dataset.yaml" and err.value.line is not None


@pytest.mark.parametrize("bad", ["../outside.png", "/etc/passwd", "scenes/../../x.png"])
def test_native_refuses_image_and_label_paths_outside_the_root(toy, bad):
    labels = toy.root / native.labels_path("toy_00")
    _edit_line(labels, 1, lambda r: r.update({"image": bad}))
    with pytest.raises(FormatError, match="leaves the dataset folder") as err:
        native.read(toy.root)
    assert err.value.line == 2
    _edit_line(labels, 1, lambda r: r.update({"image": toy.scenes[0].frames[1].image}))
    _edit_meta(toy.root, lambda m: m["scenes"][0].update({"labels": "../labels.jsonl"}))
    with pytest.raises(FormatError, match="leaves the dataset folder"):
        native.read(toy.root)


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


# -- item 3: undecodable text is a FormatError with file and line ------------------------------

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


def test_the_line_of_the_bad_byte_is_named(toy):
    labels = toy.root / native.labels_path("toy_00")
    lines = labels.read_bytes().split(b"\n")
    lines[2] = lines[2].replace(b"glue", b"gl\xfce", 1) if b"glue" in lines[2] else lines[2] + b"\xfc"
    labels.write_bytes(b"\n".join(lines))
    with pytest.raises(FormatError) as err:
        native.read(toy.root)
    assert err.value.line == 3


# -- item 8: the YOLO-OBB export obeys Ultralytics' label rule ----------------------------------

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


# -- item 9: nothing is accepted silently ------------------------------------------------------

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


@pytest.mark.parametrize("edit,message", [
    (lambda r: r["instances"][0]["obb"].__setitem__(0, True), "non-number"),
    (lambda r: r.update({"width": 64.7}), "not a whole number"),
    (lambda r: r.update({"width": True}), "not a whole number"),
    (lambda r: r.update({"width": 65}), "is 64x48"),
    (lambda r: r["instances"][0].update({"visibility": True}), "visibility"),
])
def test_native_quiet_coercions_are_refused(toy, edit, message):
    _edit_line(toy.root / native.labels_path("toy_00"), 0, edit)
    with pytest.raises(FormatError, match=message) as err:
        native.read(toy.root)
    assert err.value.line == 1


@pytest.mark.parametrize("field,value,message", [("symmetry", 1.9, "symmetry"),
                                                 ("textured", "false", "textured"),
                                                 ("ratio", True, "ratio"),
                                                 ("ratio", "2.5", "ratio")])
def test_class_table_coercions_are_refused(toy, field, value, message):
    _edit_meta(toy.root, lambda m: m["classes"][0].update({field: value}))
    with pytest.raises(FormatError, match=message) as err:
        native.read(toy.root)
    assert err.value.line is not None


def test_classes_argument_mappings_are_not_coerced_either():
    from loop_core.data.formats._common import coerce_classes

    for row in ({"name": "a", "ratio": 1.0, "symmetry": 1.9},
                {"name": "a", "ratio": 1.0, "textured": "false"}):
        with pytest.raises(ValueError, match="symmetry|textured"):
            coerce_classes([row])
    assert coerce_classes([{"name": "a", "ratio": 2, "symmetry": 2}])[0] == ClassInfo("a", 2.0, 2)


@pytest.mark.parametrize("content", [b"", b"not an image at all"])
def test_empty_or_garbage_images_are_refused_when_read(toy, content):
    toy.image_path(toy.scenes[0].frames[1]).write_bytes(content)
    with pytest.raises(FormatError, match="not a readable image") as err:
        native.read(toy.root)
    assert err.value.line == 2


def test_cvat_size_must_match_the_image(toy, tmp_path):
    xml = cvat.write(toy, tmp_path / "c")
    xml.write_text(xml.read_text().replace('width="64"', 'width="65"', 1))
    with pytest.raises(FormatError, match="65x48"):
        cvat.read(xml)


def test_training_a_frame_whose_image_broke_later_is_a_format_error(toy):
    from loop_core.train import read_image

    path = toy.image_path(toy.scenes[0].frames[0])
    path.write_bytes(b"")
    with pytest.raises(FormatError, match="cannot read image"):
        read_image(path)


def test_nan_is_refused_by_the_metrics_and_propagated_row_wise_by_the_primitives():
    """Documented in loop_core.geometry: the elementwise primitives keep IEEE semantics (a NaN
    row stays a NaN row, other rows are untouched); the metrics refuse non-finite boxes."""
    obb = np.array([[10.0, 10.0, 4.0, 2.0, 0.3], [np.nan, 1.0, 1.0, 1.0, 0.0]])
    for out in (obb_to_corners(obb), obb_to_aabb(obb), transform_obbs(obb, np.eye(2, 3)),
                corners_to_obb(obb_to_corners(obb))):
        out = out.reshape(2, -1)
        assert np.isfinite(out[0]).all() and np.isnan(out[1]).any()
    assert np.isnan(normalize_angle([0.5, np.nan])[1])
    for f in (iou_matrix, oiou_matrix):
        with pytest.raises(ValueError, match="not finite"):
            f(obb, obb[:1])


def test_huge_boxes_are_refused_by_the_metrics():
    huge = np.array([[1e155, 1e155, 1e155, 1e155, 0.0]])
    with pytest.raises(ValueError, match="too large"):
        iou_matrix(huge, huge)


def test_angle_codec_refuses_a_step_that_makes_too_many_bins():
    with pytest.raises(ValueError, match="step_deg"):
        AngleCodec(3, step_deg=1e-3)
    assert AngleCodec(1, step_deg=0.5).num_expanded == 720


# -- issue 38, item 4: bombs and oversize inputs are refused with their limit ------------------

def _write_alias_bomb(root: Path) -> None:
    text = (root / "dataset.yaml").read_text()
    lines = ["  meta:", "    level_0: &level_0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    for i in range(1, 9):
        lines.append(f"    level_{i}: &level_{i} [" + ", ".join([f"*level_{i - 1}"] * 9) + "]")
    # the first scene's meta replaced by the bomb
    head, rest = text.split("  meta:", 1)
    rest = rest.split("\n", 1)[1]
    (root / "dataset.yaml").write_text(head + "\n".join(lines) + "\n" + rest)


def test_a_yaml_alias_bomb_in_a_scenes_meta_is_refused_with_its_limit(toy):
    """9 levels of 9 aliases: 387 million strings once expanded (``loop compare`` hung at
    11.4 GB in the cells' scene fingerprint); refused at once, the limit stated."""
    import time

    from loop_core.data.formats._common import YAML_ALIAS_LIMIT

    native.write_dataset(toy)
    _write_alias_bomb(toy.root)
    start = time.perf_counter()
    with pytest.raises(FormatError, match=f"aliases expand it .* over the limit of "
                                          f"{YAML_ALIAS_LIMIT}") as err:
        native.read_dataset(toy.root)
    assert time.perf_counter() - start < 2.0
    assert str(err.value).startswith(f"{toy.root / 'dataset.yaml'}: ")


def test_a_recursive_yaml_alias_is_refused_and_plain_aliases_still_read(toy):
    native.write_dataset(toy)
    path = toy.root / "dataset.yaml"
    text = path.read_text()
    path.write_text(text.replace("format: loop-native", "format: loop-native\nloop: &loop [1, *loop]", 1))
    with pytest.raises(FormatError, match="refers to a node that holds it"):
        native.read_dataset(toy.root)
    head, rest = text.split("  meta:", 1)
    rest = rest.split("\n", 1)[1]
    path.write_text(head + "  meta: &shared {split: train, light: dim}\n" + rest.replace(
        "  meta:", "  meta: *shared\n  old_meta:", 1))
    data = native.read_dataset(toy.root)
    assert data.scenes[0].meta["light"] == "dim"


def _png(path: Path, width: int, height: int) -> Path:
    """A black grey PNG of ``width`` x ``height``: a few kB for tens of megapixels."""
    import struct
    import zlib

    def chunk(kind, data):
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    raw = zlib.compress(b"\0" * ((width + 1) * height), 9)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height,
                                                                      8, 0, 0, 0, 0))
                     + chunk(b"IDAT", raw) + chunk(b"IEND", b""))
    return path


def test_an_image_over_the_pixel_limit_is_refused_before_it_is_decoded(tmp_path, toy):
    """An image of 48 MP (a 47 kB PNG) or 200 MP is a FormatError stating the limit wherever
    LOOP reads images: training and evaluation (``read_image``), ``loop predict`` (a file, a
    folder), ``loop label``'s image folders, the torch dataset (``load_image``), and a
    dataset's frame declaring such a size
    (108 MP took 6 GB: about 48 bytes a pixel)."""
    import time

    from loop_core.commands.predict import frames_of
    from loop_core.data.formats._common import MAX_IMAGE_PIXELS
    from loop_core.inference import read_image
    from loop_core.labeling.video_io import VideoSource

    folder = tmp_path / "frames"
    folder.mkdir()
    big = _png(folder / "000000.png", 8000, 6000)
    huge = _png(tmp_path / "huge.png", 20000, 10000)
    limit = f"over the limit of {MAX_IMAGE_PIXELS} "
    start = time.perf_counter()
    for path in (big, huge):
        with pytest.raises(FormatError, match=limit):
            read_image(path)
        with pytest.raises(FormatError, match=limit):
            list(frames_of(path))
    with pytest.raises(FormatError, match=limit):
        list(frames_of(folder))
    with pytest.raises(FormatError, match=limit):
        list(VideoSource.of(folder).frames())
    from loop_core.data.torch_dataset import load_image

    with pytest.raises(FormatError, match=limit):
        load_image(big)
    assert time.perf_counter() - start < 10.0
    native.write_dataset(toy)
    labels = toy.root / "scenes" / toy.scenes[0].name / "labels.jsonl"
    _edit_line(labels, 0, lambda rec: rec.update(width=10000, height=10000))
    with pytest.raises(FormatError, match=f"10000x10000 = 100000000 pixels, over the limit of "
                                          f"{MAX_IMAGE_PIXELS}") as err:
        native.read_dataset(toy.root, check_images=False)
    assert str(err.value).startswith(f"{labels}:1: ")
