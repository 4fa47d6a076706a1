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
