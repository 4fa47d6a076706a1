"""ONNX export of a LOOP model, and the small post-processing that completes it.

The exported graph is the detector plugin's module in eval mode: input ``image`` float32
``(3, H, W)`` RGB in ``[0, 1]`` (H and W dynamic), outputs ``boxes (M,4)`` xyxy pixels,
``labels (M,)`` expanded classes and ``scores (M,)``. The LOOP decode stays outside the graph, in
:func:`postprocess`: bin-aware NMS, angle refinement and u2o, plain NumPy (no custom ONNX ops,
so any runtime runs the graph). ``<model>.loop.json`` beside the ``.onnx`` file holds what
:func:`postprocess` needs (codec, class table, wrapper options)::

    import onnxruntime as ort
    from loop_core.export import load_sidecar, postprocess
    session = ort.InferenceSession("model.onnx")
    meta = load_sidecar("model.onnx")
    boxes, labels, scores = session.run(None, {"image": image_chw_float32})
    pred = postprocess(boxes, labels, scores, meta)   # {"obb": (K,5), "cls": (K,), "score": (K,)}
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from loop_core.codec import AngleCodec
from loop_core.data.model import ClassInfo
from loop_core.io import atomic_open, atomic_write_json
from loop_core.model_io import make_wrapper

SIDECAR_SUFFIX = ".loop.json"


def sidecar_path(onnx_path: str | Path) -> Path:
    onnx_path = Path(onnx_path)
    return onnx_path.with_name(onnx_path.stem + SIDECAR_SUFFIX)


class _ExportAdapter(torch.nn.Module):
    """One image in, ``(boxes, labels, scores)`` out, in that order (a detector's output dict
    has no fixed key order, and ONNX outputs are positional)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor):
        out = self.model([image])[0]
        return out["boxes"], out["labels"], out["scores"]


def export_onnx(model: torch.nn.Module, meta: dict, path: str | Path, height: int = 480,
                width: int = 640, opset: int = 17) -> Path:
    """Export ``model`` (eval mode) to ``path`` (atomic) and write its sidecar; returns ``path``."""
    path = Path(path)
    model.eval()
    example = torch.rand(3, height, width)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with atomic_open(path, "wb") as fh:
            torch.onnx.export(_ExportAdapter(model).eval(), (example,), fh, opset_version=opset, dynamo=False,
                              input_names=["image"], output_names=["boxes", "labels", "scores"],
                              dynamic_axes={"image": {1: "height", 2: "width"},
                                            "boxes": {0: "detections"}, "labels": {0: "detections"},
                                            "scores": {0: "detections"}})
    atomic_write_json(sidecar_path(path), meta)
    return path


def load_sidecar(onnx_path: str | Path) -> dict:
    path = sidecar_path(onnx_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: it is written by `loop export` beside the model")
    return json.loads(path.read_text())


def postprocess(boxes, labels, scores, meta: dict) -> dict:
    """Raw ONNX outputs of one image -> oriented predictions (the LOOP wrapper's decode)."""
    classes = [ClassInfo(**c) for c in meta["classes"]]
    codec = AngleCodec(len(classes), step_deg=meta["codec"]["step_deg"],
                       symmetry=meta["codec"]["symmetry"])
    wrapper = make_wrapper(classes, codec, meta["wrapper"])
    return wrapper.decode(np.asarray(boxes), np.asarray(labels), np.asarray(scores))
