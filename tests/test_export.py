"""``loop export``'s files beside the ONNX graph (``loop_core.export``): the sidecar names the
pose templates exported with the model, and nothing else is read as them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch


class _Fixed(torch.nn.Module):
    """A detector that always finds one box (enough for the export's files)."""

    def forward(self, images):
        image = images[0]
        boxes = torch.stack([torch.tensor([4.0, 4.0, 20.0, 12.0]) + image.mean() * 0])
        return [{"boxes": boxes, "labels": torch.zeros(1, dtype=torch.int64),
                 "scores": torch.full((1,), 0.9)}]


META = {"classes": [{"name": "a", "ratio": 2.0, "symmetry": 2, "textured": False}],
        "codec": {"step_deg": 30.0, "symmetry": [2]}, "wrapper": {}}


def _state(value: float, length=None):
    part = {"intensity": np.full((3, 8, 16), value, np.float32),
            "edges": np.full((3, 8, 16), value, np.float32),
            "w_intensity": np.ones((8, 16), np.float32), "w_edges": np.ones((8, 16), np.float32),
            "top_w": 12.0, "top_h": 6.0}
    if length is not None:
        part["length_px"] = length
    return {"version": 1, "templates": [part]}


def test_an_export_without_a_pose_stage_drops_another_models_templates(tmp_path):
    """``loop export`` to a path holding an older model's ``.pose.npz``, for a model without a
    pose stage: the file is removed and, were it put back, not read (postprocess used to apply
    it: 415 -> 323 detections over 30 images)."""
    from loop_core.export import export_onnx, load_sidecar, pose_path, write_pose_templates

    path = tmp_path / "model.onnx"
    write_pose_templates(path, _state(0.5))  # the older model's
    export_onnx(_Fixed(), META, path, height=32, width=48)
    assert not pose_path(path).exists()
    assert "pose" not in load_sidecar(path)
    write_pose_templates(path, _state(0.5))  # copied back beside it
    assert "pose" not in load_sidecar(path)


def test_templates_that_are_not_the_exported_ones_are_refused(tmp_path):
    from loop_core.errors import CheckpointError
    from loop_core.export import export_onnx, load_sidecar, pose_path, write_pose_templates

    path = tmp_path / "model.onnx"
    export_onnx(_Fixed(), META, path, height=32, width=48, pose=_state(0.5, length=30.0))
    meta = load_sidecar(path)
    assert meta["pose"]["templates"][0]["length_px"] == 30.0
    assert json.loads((tmp_path / "model.loop.json").read_text())["pose_templates"]["file"] \
        == "model.pose.npz"
    write_pose_templates(path, _state(0.25, length=30.0))  # another model's, same name
    with pytest.raises(CheckpointError, match=f"^{pose_path(path)} is not the one exported"):
        load_sidecar(path)
    pose_path(path).unlink()
    with pytest.raises(CheckpointError, match="is missing.*export the model again"):
        load_sidecar(path)


def test_the_templates_keep_the_parts_length(tmp_path):
    """``length_px`` (the pose stage's length start) travels in the ``.pose.npz``: the ONNX
    path skipped that start (1 image in 30 differed from the checkpoint's detections)."""
    from loop_core.export import read_pose_templates, write_pose_templates

    write_pose_templates(tmp_path / "m.onnx", _state(0.5, length=41.5))
    assert read_pose_templates(tmp_path / "m.onnx", 1)["templates"][0]["length_px"] == 41.5
    write_pose_templates(tmp_path / "n.onnx", _state(0.5))
    assert "length_px" not in read_pose_templates(tmp_path / "n.onnx", 1)["templates"][0]


def _npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _crafted_pose_files(path):
    """``.pose.npz`` files beside ``path`` that are not what ``loop export`` writes, each with
    the words its error must say."""
    good = {"version": np.asarray(1), "0/intensity": np.zeros((3, 8, 16), np.float32),
            "0/edges": np.zeros((3, 8, 16), np.float32),
            "0/w_intensity": np.ones((8, 16), np.float32),
            "0/w_edges": np.ones((8, 16), np.float32), "0/top": np.asarray([12.0, 6.0])}
    yield lambda p: p.write_bytes(b"PK\x03\x04 not a zip"), "cannot be read"
    yield lambda p: p.write_bytes(b""), "cannot be read"
    yield lambda p: _npz(p, r=np.zeros(3)), "no member 'version'"
    yield lambda p: _npz(p, **{k: v for k, v in good.items() if k != "0/edges"}), "no member '0/edges'"
    yield lambda p: _npz(p, **{**good, "0/intensity": np.zeros((8, 16), np.float32)}), "shape"
    yield lambda p: _npz(p, **{**good, "0/w_edges": np.ones((4, 4), np.float32)}), "shape"
    yield lambda p: _npz(p, **{**good, "0/edges": np.full((3, 8, 16), np.nan, np.float32)}), \
        "not finite"
    yield lambda p: _npz(p, **{**good, "0/top": np.asarray([np.inf, 6.0])}), "top_w=inf"
    yield lambda p: _npz(p, **{**good, "0/top": np.asarray([1.0])}), "cannot be read"
    yield lambda p: _npz(p, **{**good, "version": np.asarray(7)}), "version 7"
    yield lambda p: _npz(p, **{**good, "0/intensity": np.array([object()] * 3)}), "cannot be read"


def test_crafted_pose_templates_are_one_error_naming_the_file(tmp_path):
    """A ``.pose.npz`` that is no zip, lacks a member, holds another shape, NaN or an object
    array is a ``CheckpointError`` naming it and the fix (they were ``KeyError``, ``ValueError``
    or ``BadZipFile`` tracebacks, or NaN scores later)."""
    from loop_core.errors import CheckpointError
    from loop_core.export import pose_path, read_pose_templates

    onnx = tmp_path / "m.onnx"
    for write, words in _crafted_pose_files(onnx):
        write(pose_path(onnx))
        with pytest.raises(CheckpointError) as err:
            read_pose_templates(onnx, 1)
        message = str(err.value)
        assert message.startswith(f"{pose_path(onnx)}: ") and "\n" not in message, message
        assert words in message and "export the model again" in message, (words, message)


def test_a_truncated_sidecar_names_its_file(tmp_path):
    from loop_core.errors import RecordError
    from loop_core.export import export_onnx, load_sidecar, sidecar_path

    path = tmp_path / "model.onnx"
    export_onnx(_Fixed(), META, path, height=32, width=48)
    text = sidecar_path(path).read_text()
    sidecar_path(path).write_text(text[: len(text) // 2])
    with pytest.raises(RecordError, match=f"^{sidecar_path(path)}: truncated JSON.*export the model again"):
        load_sidecar(path)


def test_a_deflate_bomb_or_an_oversized_template_is_refused_with_its_limit(tmp_path):
    """Issue 38, item 4: a ``.pose.npz`` whose arrays would take more than a template of the
    largest size per class is refused before anything is decompressed (a 7 MB file reached
    6.7 GB), and so is one whose header lies about its size; a template over
    ``MAX_TEMPLATE_SIDE`` a side is refused (2000x2000 cost 29 s per detection)."""
    import io
    import time
    import zipfile

    from loop_core.errors import CheckpointError
    from loop_core.export import pose_file_limit, pose_path, read_pose_templates
    from loop_core.pose.options import MAX_TEMPLATE_SIDE

    onnx = tmp_path / "m.onnx"
    limit = pose_file_limit(1)
    with open(pose_path(onnx), "wb") as fh:
        np.savez_compressed(fh, version=np.asarray(1),
                            **{"0/intensity": np.zeros(limit // 4 + 1, np.float32)})
    assert pose_path(onnx).stat().st_size < limit // 100  # a small file
    start = time.perf_counter()
    with pytest.raises(CheckpointError, match=f"uncompressed, over the limit of {limit} "):
        read_pose_templates(onnx, 1)
    assert time.perf_counter() - start < 2.0
    # a member whose zip entry is small but whose .npy header claims a huge array
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (100_000, 100_000)})
    with zipfile.ZipFile(pose_path(onnx), "w") as archive:
        archive.writestr("version.npy", header.getvalue() + b"\0" * 16)
    with pytest.raises(CheckpointError, match=f"headers declare more than {limit} bytes"):
        read_pose_templates(onnx, 1)
    side = MAX_TEMPLATE_SIDE + 1
    big = {"intensity": np.zeros((3, 8, side), np.float32), "edges": np.zeros((3, 8, side), np.float32),
           "w_intensity": np.ones((8, side), np.float32), "w_edges": np.ones((8, side), np.float32),
           "top_w": 12.0, "top_h": 6.0}
    from loop_core.export import write_pose_templates

    write_pose_templates(onnx, {"version": 1, "templates": [big]})
    with pytest.raises(CheckpointError, match=f"over the limit of {MAX_TEMPLATE_SIDE} px a side"):
        read_pose_templates(onnx, 1)


def test_the_sidecar_carries_the_classes_shapes_into_postprocess(tmp_path):
    """A model whose class has two shapes decodes the same from its ONNX export: the sidecar
    holds ``meta["shape_modes"]`` and :func:`postprocess` fits each box to the likeliest."""
    pytest.importorskip("onnx")
    from loop_core.export import export_onnx, load_sidecar, postprocess

    meta = {**META, "shape_modes": {"ratios": [[1.5, 6.0]], "shares": [[0.5, 0.5]]}}
    path = tmp_path / "model.onnx"
    export_onnx(_Fixed(), meta, path, height=32, width=48)
    sidecar = load_sidecar(path)
    assert sidecar["shape_modes"] == meta["shape_modes"]
    # a 6:1 box at 30 degrees (bin 1 of the 30-degree codec: its exact AABB)
    from loop_core.geometry import obb_to_aabb

    box = obb_to_aabb(np.array([[100.0, 100.0, 240.0, 40.0, np.radians(30)]]))
    fitted = postprocess(box, np.array([1]), np.array([0.9]), sidecar)["obb"][0]
    assert fitted[2] / fitted[3] == pytest.approx(6.0, rel=1e-6)
    one = postprocess(box, np.array([1]), np.array([0.9]), META)["obb"][0]
    assert abs(one[2] / one[3] - 6.0) > 1.0


def test_the_graph_runs_only_the_size_it_was_traced_at(tmp_path):
    """The detector's resizing is traced with the export's size: the sidecar records it, and an
    image (or a quarter-turned view) of another size is refused with the fix, where it would
    give wrong boxes (a 480x640 graph halved the boxes of a 960x1280 frame)."""
    from loop_core.errors import UserError
    from loop_core.export import (INPUT_HW, check_graph_views, export_onnx, graph_input,
                                  graph_views, load_sidecar)

    path = tmp_path / "model.onnx"
    export_onnx(_Fixed(), META, path, height=32, width=48)
    meta = load_sidecar(path)
    assert meta[INPUT_HW] == [32, 48]
    assert graph_input(np.zeros((32, 48, 3), np.uint8), meta).shape == (3, 32, 48)
    with pytest.raises(UserError, match=r"traced at 32x48 .*this image is 64x96: export the model "
                                        r"again at this size \(loop export height=64 width=96\)"):
        graph_input(np.zeros((64, 96, 3), np.uint8), meta)
    with pytest.raises(UserError, match="a quarter turn of wrapper.views"):
        graph_input(np.zeros((48, 32, 3), np.uint8), meta)
    check_graph_views(meta, ("rot180", "hflip", "vflip"))
    assert graph_views(meta, ("rot90", "rot180", "rot270", "hflip")) == ("rot180", "hflip")
    assert graph_views({**meta, INPUT_HW: [40, 40]}, ("rot90",)) == ("rot90",)
    with pytest.raises(UserError, match=r"the views rot90, rot270 .* to 48x32"):
        check_graph_views(meta, ("rot90", "rot180", "rot270"))
    check_graph_views({**meta, INPUT_HW: [40, 40]}, ("rot90",))  # square: a turn keeps the size
    older = {k: v for k, v in meta.items() if k != INPUT_HW}  # a sidecar before the record
    check_graph_views(older, ("rot90",))
    assert graph_input(np.zeros((64, 96, 3), np.uint8), older).shape == (3, 64, 96)


def test_onnx_predictor_refuses_views_its_graph_cannot_run(tmp_path):
    pytest.importorskip("onnxruntime")
    from loop_core.errors import UserError
    from loop_core.export import export_onnx, onnx_predictor

    path = tmp_path / "model.onnx"
    export_onnx(_Fixed(), {**META, "wrapper": {"views": ["rot90", "rot180", "rot270"]}}, path,
                height=32, width=48)
    own, _ = onnx_predictor(path)  # the sidecar's views that the graph can run
    assert own.views == ("rot180",)
    with pytest.raises(UserError, match=f"{path}: traced at 32x48"):
        onnx_predictor(path, views=["rot90", "rot180"])  # asked for: refused, not dropped
    predict, _ = onnx_predictor(path, views=())
    assert len(predict([np.zeros((32, 48, 3), np.uint8)])[0]["score"]) == 1
    with pytest.raises(UserError, match="this image is 64x96"):
        predict([np.zeros((64, 96, 3), np.uint8)])
