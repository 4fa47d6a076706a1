"""LOOP's native format: round trip, the ways to point at it, every bad input, atomic writes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from loop_core.data import ClassInfo, Dataset, Frame, Scene
from loop_core.data.errors import FormatError
from loop_core.data.formats import native
from loop_core.data.toy import make_toy_dataset


@pytest.fixture
def toy(tmp_path) -> Dataset:
    return make_toy_dataset(tmp_path / "ds", scenes=2, frames=3, size=(48, 32))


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
