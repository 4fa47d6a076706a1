"""LOOP's native format: round trip, the ways to point at it, every bad input (paths that leave
the dataset, undecodable text, quiet coercions, YAML bombs, images over the pixel limit), atomic
writes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from loop_core.data import ClassInfo, Dataset, Frame, Scene
from loop_core.data.errors import FormatError
from loop_core.data.formats import native


def _files(root):
    return {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_round_trip_keeps_everything(toy):
    back = native.read_dataset(toy.root)
    assert back.classes == toy.classes and back.name == "toy"
    assert [(s.name, s.meta) for s in back.scenes] == [(s.name, s.meta) for s in toy.scenes]
    for (_, a), (_, b) in zip(toy.frames(), back.frames()):
        assert (a.image, a.width, a.height) == (b.image, b.width, b.height)
        assert np.array_equal(a.obb, b.obb)  # JSON floats are exact
        assert np.array_equal(a.cls, b.cls) and np.allclose(a.visibility, b.visibility)


def test_file_layout_is_human_readable(toy):
    meta = (toy.root / "dataset.yaml").read_text()
    assert meta.startswith("format: loop-native\nversion: 1\nname: toy\n")
    assert "- {name: glue, ratio: 2.5, symmetry: 1, textured: true}" in meta
    lines = (toy.root / native.labels_path("toy_00")).read_text().splitlines()
    assert len(lines) == 3
    rec = json.loads(lines[0])
    assert rec["image"] == "scenes/toy_00/images/000000.png"
    assert rec["instances"][0]["class"] in ("glue", "clip", "nut")


def test_read_from_yaml_or_one_scene(toy):
    assert native.read(toy.root / "dataset.yaml").class_names == toy.class_names
    one = native.read(toy.root / native.labels_path("toy_01"))
    assert [s.name for s in one.scenes] == ["toy_01"] and len(one.scenes[0]) == 3


def test_read_against_another_class_table(toy):
    table = [ClassInfo("nut", 1.0, 0), ClassInfo("glue", 2.5, 1, True), ClassInfo("clip", 1.0, 4)]
    ds = native.read(toy.root, classes=table)
    assert ds.class_names == ["nut", "glue", "clip"]
    for (_, a), (_, b) in zip(toy.frames(), ds.frames()):
        assert [toy.class_names[c] for c in a.cls] == [ds.class_names[c] for c in b.cls]
    with pytest.raises(FormatError, match="not in the given class table"):
        native.read(toy.root, classes=["glue"])


def test_write_to_a_new_folder_copies_images(toy, tmp_path):
    out = tmp_path / "copy"
    native.write(toy, out)
    back = native.read_dataset(out)
    assert [f.image for _, f in back.frames()] == [f.image for _, f in toy.frames()]
    assert all((out / f.image).read_bytes() == (toy.root / f.image).read_bytes()
               for _, f in toy.frames())


# -- bad input ---------------------------------------------------------------------------------

def _edit_record(toy, lineno: int, fn) -> "Path":
    path = toy.root / native.labels_path("toy_00")
    lines = path.read_text().splitlines()
    rec = json.loads(lines[lineno - 1])
    fn(rec)
    lines[lineno - 1] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda r: r["instances"][0].update({"class": "zebra"}), "unknown class 'zebra'"),
    (lambda r: r["instances"][0]["obb"].__setitem__(0, float("nan")), "NaN"),
    (lambda r: r["instances"][0]["obb"].__setitem__(2, -3.0), "size must be positive"),
    (lambda r: r["instances"][0]["obb"].__setitem__(3, 0.0), "size must be positive"),
    (lambda r: r["instances"][0].update({"obb": [1, 2, 3]}), r"\[cx, cy, w, h, theta\]"),
    (lambda r: r["instances"][0].update({"visibility": 1.5}), r"visibility must be a number in \[0, 1\]"),
    (lambda r: r.update({"width": "wide"}), "non-integer 'width'"),
    (lambda r: r.update({"height": 0}), "not positive"),
    (lambda r: r.update({"instances": {"a": 1}}), "'instances' must be a list"),
    (lambda r: r.update({"image": "scenes/toy_00/images/gone.png"}), "does not exist"),
])
def test_bad_record_names_file_and_line(toy, edit, message):
    path = _edit_record(toy, 2, edit)
    with pytest.raises(FormatError, match=message) as err:
        native.read_dataset(toy.root)
    assert err.value.path == path and err.value.line == 2
    assert f"{path}:2" in str(err.value)


def test_missing_image_is_fine_without_the_check(toy):
    _edit_record(toy, 2, lambda r: r.update({"image": "scenes/toy_00/images/gone.png"}))
    ds = native.read_dataset(toy.root, check_images=False)
    assert ds.scenes[0].frames[1].image.endswith("gone.png")


def test_truncated_label_file(toy):
    path = toy.root / native.labels_path("toy_01")
    text = path.read_text()
    path.write_text(text[: len(text) - 25])  # a kill in the middle of the last line
    with pytest.raises(FormatError, match="truncated") as err:
        native.read_dataset(toy.root)
    assert err.value.path == path and err.value.line == 3


def test_missing_label_file(toy):
    path = toy.root / native.labels_path("toy_01")
    path.unlink()
    with pytest.raises(FormatError, match="label file does not exist") as err:
        native.read_dataset(toy.root)
    assert err.value.path == path


@pytest.mark.parametrize("edit, line, message", [
    (lambda t: t.replace("ratio: 2.5", "ratio: -1"), 5, "ratio"),
    (lambda t: t.replace("symmetry: 4", "symmetry: 3"), 6, "symmetry"),
    (lambda t: t.replace("name: clip", "name: glue"), 6, "listed twice"),
    (lambda t: t.replace("name: toy_01", "name: toy_00"), 12, "listed twice"),
    (lambda t: t.replace("format: loop-native", "format: other"), 1, "expected 'loop-native'"),
    (lambda t: t.replace("classes:\n", "classes: [\n"), None, "invalid YAML"),
])
def test_bad_dataset_yaml_names_the_line(toy, edit, line, message):
    path = toy.root / "dataset.yaml"
    path.write_text(edit(path.read_text()))
    with pytest.raises(FormatError, match=message) as err:
        native.read_dataset(toy.root)
    assert err.value.path == path
    if line is not None:
        assert err.value.line == line
    else:
        assert err.value.line is not None


def test_not_a_dataset_folder(tmp_path):
    with pytest.raises(FormatError, match="no dataset.yaml"):
        native.read_dataset(tmp_path)


# -- atomic writes ------------------------------------------------------------------------------

def test_write_scene_failing_midway_keeps_the_old_file(toy, monkeypatch):
    path = toy.root / native.labels_path("toy_00")
    before = _files(toy.root)
    real = native.frame_record
    calls = {"n": 0}

    def failing(frame, classes):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("killed")
        return real(frame, classes)

    monkeypatch.setattr(native, "frame_record", failing)
    scene = toy.scenes[0]
    scene.frames[0].obb[:, 0] += 1.0  # a change that must not reach the disk
    with pytest.raises(RuntimeError, match="killed"):
        native.write_scene(toy.root, scene, toy.classes)
    assert _files(toy.root) == before  # old file intact, no temporary left
    assert native.read_dataset(toy.root).scenes[0].frames[0].obb[0, 0] == pytest.approx(
        toy.scenes[0].frames[0].obb[0, 0] - 1.0)
    assert path.read_bytes() == before[path]


def test_write_dataset_refuses_bad_data_before_touching_disk(toy):
    before = _files(toy.root)
    toy.scenes[0].frames[0].obb[:, 0] += 1.0  # valid change in scene 0 ...
    toy.scenes[1].frames[2].obb[1, 3] = math.nan  # ... and a bad box in scene 1
    with pytest.raises(ValueError, match="toy_01.*frame 2.*NaN"):
        native.write_dataset(toy)
    assert _files(toy.root) == before


def test_write_scene_refuses_unknown_class(toy):
    before = _files(toy.root)
    toy.scenes[0].frames[0].cls[0] = 7
    with pytest.raises(ValueError, match="class index outside"):
        native.write_scene(toy.root, toy.scenes[0], toy.classes)
    assert _files(toy.root) == before


def test_write_dataset_rejects_duplicate_scene_names(tmp_path):
    frame = Frame("a.png", 10, 10)
    ds = Dataset([ClassInfo("a", 1.0)], [Scene("s", [frame]), Scene("s", [frame])], tmp_path)
    with pytest.raises(ValueError, match="duplicate scene names"):
        native.write_dataset(ds)
    assert not any(tmp_path.iterdir())


def test_class_without_ratio_is_an_error(toy):
    path = toy.root / "dataset.yaml"
    path.write_text(path.read_text().replace("{name: clip, ratio: 1.0,", "{name: clip,"))
    with pytest.raises(FormatError, match="'clip' has no ratio") as err:
        native.read_dataset(toy.root)
    assert err.value.line == 6


# -- paths never leave the dataset folder ---------------------------------------------------------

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


# -- undecodable text and quiet coercions are refused at their line -------------------------------

def test_the_line_of_the_bad_byte_is_named(toy):
    labels = toy.root / native.labels_path("toy_00")
    lines = labels.read_bytes().split(b"\n")
    lines[2] = lines[2].replace(b"glue", b"gl\xfce", 1) if b"glue" in lines[2] else lines[2] + b"\xfc"
    labels.write_bytes(b"\n".join(lines))
    with pytest.raises(FormatError) as err:
        native.read(toy.root)
    assert err.value.line == 3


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


@pytest.mark.parametrize("content", [b"", b"not an image at all"])
def test_empty_or_garbage_images_are_refused_when_read(toy, content):
    toy.image_path(toy.scenes[0].frames[1]).write_bytes(content)
    with pytest.raises(FormatError, match="not a readable image") as err:
        native.read(toy.root)
    assert err.value.line == 2


# -- bombs and oversize inputs are refused with their limit (issue 38, item 4) --------------------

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
