"""The box stage through ``loop export``: its network beside the graph (``.boxes.npz``), named
by the sidecar, run by ``postprocess(..., image=)`` and ``onnx_predictor`` as the checkpoint
runs it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.box_stage.test_stage import random_stage
from tests.test_export import META, _Fixed


def test_the_exported_box_stage_moves_the_boxes_as_the_checkpoint_s(tmp_path):
    from loop_core.export import boxes_path, export_onnx, load_sidecar, postprocess, sidecar_wrapper

    stage = random_stage(5, classes=1)
    path = tmp_path / "model.onnx"
    export_onnx(_Fixed(), META, path, height=32, width=48, boxes=stage.state())
    assert json.loads((tmp_path / "model.loop.json").read_text())["box_stage"]["file"] \
        == "model.boxes.npz"
    assert boxes_path(path).stat().st_size < 6e6
    meta = load_sidecar(path)
    image = np.random.default_rng(0).integers(0, 255, (32, 48, 3), dtype=np.uint8)
    raw = (np.array([[4.0, 4, 20, 12]]), np.array([0]), np.array([0.9]))
    moved = postprocess(*raw, meta, image=image)
    own = postprocess(*raw, meta)  # no image: neither stage
    np.testing.assert_allclose(moved["obb"], stage.refine_boxes(image, own["obb"]), atol=1e-9)
    assert not np.allclose(moved["obb"], own["obb"])
    off = {**meta, "wrapper": {"boxes": {"enabled": False}}}
    np.testing.assert_array_equal(postprocess(*raw, off, image=image)["obb"], own["obb"])
    assert sidecar_wrapper(meta).refines_boxes and sidecar_wrapper(meta).boxes.num_classes == 1


def test_an_export_without_a_box_stage_drops_another_model_s_and_a_changed_file_is_refused(tmp_path):
    from loop_core.errors import CheckpointError
    from loop_core.export import boxes_path, export_onnx, load_sidecar, write_box_stage

    path = tmp_path / "model.onnx"
    write_box_stage(path, random_stage(1).state())  # an older model's
    export_onnx(_Fixed(), META, path, height=32, width=48)
    assert not boxes_path(path).exists()
    write_box_stage(path, random_stage(1).state())
    assert "boxes" not in load_sidecar(path)  # the sidecar says there is none: not read
    export_onnx(_Fixed(), META, path, height=32, width=48, boxes=random_stage(2).state())
    write_box_stage(path, random_stage(3).state())  # another model's, same name
    with pytest.raises(CheckpointError, match=f"^{boxes_path(path)} is not the one exported"):
        load_sidecar(path)


@pytest.mark.parametrize("crafted, problem", [
    ({"version": np.asarray(1), "crop": np.asarray([128, 64])}, "not the box stage's network"),
    ({"version": np.asarray(2), "crop": np.asarray([128, 64])}, "version 2"),
    ({"crop": np.asarray([128, 64])}, "cannot be read"),
])
def test_a_crafted_box_file_is_one_error_naming_it(tmp_path, crafted, problem):
    from loop_core.errors import CheckpointError
    from loop_core.export import boxes_path, read_box_stage

    path = tmp_path / "m.onnx"
    np.savez(boxes_path(path), **crafted)
    with pytest.raises(CheckpointError, match=f"^{boxes_path(path)}: .*{problem}.*export the model again"):
        read_box_stage(path)


def test_the_export_check_compares_the_box_stage_on_its_own(tmp_path):
    """``loop export check=true``: the graph and decode compared without the box stage, then the
    sidecar's stage against the checkpoint's on the same boxes: the same network passes, another
    one or none fails."""
    import cv2

    from loop_core.commands.export import compare_with_onnxruntime
    from loop_core.export import export_onnx, load_sidecar, sidecar_wrapper

    path, frame = tmp_path / "model.onnx", tmp_path / "frame.png"
    cv2.imwrite(str(frame), np.random.default_rng(1).integers(0, 255, (32, 48, 3), dtype=np.uint8))
    export_onnx(_Fixed(), META, path, height=32, width=48, boxes=random_stage(5).state())

    def check(wrapper):
        return compare_with_onnxruntime(_Fixed(), path, load_sidecar(path), 32, 48,
                                        image_path=frame, wrapper=wrapper)

    same = sidecar_wrapper(load_sidecar(path))
    assert check(same) == (0.0, 1)
    other = sidecar_wrapper(load_sidecar(path))
    other.attach_boxes(random_stage(6).state())
    assert check(other)[0] > 1e-3
    other.boxes = None
    assert check(other)[0] == float("inf")


def test_a_sidecar_s_box_network_is_built_once_and_each_wrapper_keeps_its_options(tmp_path):
    """``postprocess`` and ``predict_image`` build the sidecar's wrapper for every image: the
    network is built once per sidecar state, each wrapper's options its own."""
    from loop_core.export import export_onnx, load_sidecar, sidecar_wrapper

    path = tmp_path / "model.onnx"
    export_onnx(_Fixed(), META, path, height=32, width=48, boxes=random_stage(5).state())
    meta = load_sidecar(path)
    first, second = sidecar_wrapper(meta), sidecar_wrapper(meta)
    assert first.boxes.net is second.boxes.net
    first.boxes.config.iterations = 3
    assert second.boxes.config.iterations == 1
    off = sidecar_wrapper({**meta, "wrapper": {"boxes": {"enabled": False}}})
    assert off.boxes.net is first.boxes.net and not off.refines_boxes
    other = load_sidecar(path)  # the same file read again: another state, its own network
    assert sidecar_wrapper(other).boxes.net is not first.boxes.net
