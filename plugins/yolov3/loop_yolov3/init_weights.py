"""A YOLOv3 detector's starting point from a LOOP pretraining (``detector.init_weights``).

``init_weights: synthetic`` (the ``yolov3_tiny`` preset's default) starts the detector from the
weights shipped in this package, ``weights/yolov3_<variant>_synthetic.pt``: a ``yolov3_tiny``
trained on LOOP's pretraining corpus of procedural parts on every table kind
(:mod:`loop_core.pretraining`, rebuilt by ``make pretrained-weights``). A PATH starts it
from any file :func:`export` wrote. The file holds the backbone, the neck and the prediction
convs' box and objectness rows: what does not depend on the user's classes. The class rows start
fresh (the user's parts are not the corpus's), and nothing is frozen.

The file is a dict ``{"format", "state_dict", "meta"}`` of tensors (floats in half precision)
and plain values, loaded with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from loop_core.errors import UserError

log = logging.getLogger(__name__)

FORMAT = "loop-yolov3-init/1"
SYNTHETIC = "synthetic"
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


class InitWeightsError(UserError, ValueError):
    """An ``init_weights`` file that is missing, unreadable or does not fit the detector (one
    line from ``loop train``, no traceback)."""


def synthetic_path(variant: str) -> Path:
    """The shipped weights of ``variant`` (``tiny``): ``weights/yolov3_<variant>_synthetic.pt``."""
    return WEIGHTS_DIR / f"yolov3_{variant}_synthetic.pt"


def _box_rows(model) -> int:
    return int(model.head.num_anchors) * 5


def transferable(state: dict[str, torch.Tensor], box_rows: int) -> dict[str, torch.Tensor]:
    """The tensors of a detector ``state`` dict that do not depend on its classes: the backbone,
    the neck (``head.fuse``, ``head.lateral``), each prediction block's 3x3 conv, and the first
    ``box_rows`` (anchors x 5: box and objectness) rows of its last conv, stored under
    ``head.predict.<s>.box_obj.{weight,bias}``."""
    out = {}
    for key, value in state.items():
        parts = key.split(".")
        if key.startswith(("backbone.", "head.fuse.", "head.lateral.")):
            out[key] = value
        elif key.startswith("head.predict.") and len(parts) > 3 and parts[3] == "0":
            out[key] = value
        elif key.startswith("head.predict.") and len(parts) == 5 and parts[3] == "1":
            out[".".join(parts[:3] + ["box_obj", parts[4]])] = value[:box_rows]
    return out


def export(checkpoint: str | Path, out: str | Path, meta: dict | None = None) -> dict:
    """Write the class-free tensors of a ``loop train`` checkpoint of a YOLOv3 model to ``out``
    (atomically); returns the file's ``meta`` (the detector's options and ``meta``)."""
    from loop_core.io import atomic_save_torch
    from loop_core.model_io import read_checkpoint

    ckpt = read_checkpoint(checkpoint)
    detector = dict(ckpt["meta"]["detector"])
    box_rows = int(detector.get("anchors_per_scale", 3)) * 5  # per prediction conv
    # float tensors in half precision: half the file, and a start needs no more
    state = {k: v.half() if v.is_floating_point() else v
             for k, v in transferable(ckpt["model"], box_rows).items()}
    keep = ("variant", "backbone", "width_multiple", "depth_multiple", "strides",
            "anchors_per_scale", "input_size")
    info = {"detector": {k: detector[k] for k in keep if k in detector}, **(meta or {})}
    atomic_save_torch({"format": FORMAT, "state_dict": state, "meta": info}, out)
    return info


def read(path: str | Path) -> dict:
    """The dict of an ``init_weights`` file (checked), without running any code."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise InitWeightsError(f"init_weights={str(path)!r}: no such file. Give a file written by "
                               f"`make pretrained-weights` (loop_yolov3.init_weights.export), "
                               f"'synthetic' for the shipped one, or null for random weights.")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InitWeightsError(f"{path}: not an init_weights file ({str(exc).splitlines()[0][:160]})."
                               f" Write one with loop_yolov3.init_weights.export.") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise InitWeightsError(f"{path}: not an init_weights file (no format {FORMAT!r}). Write "
                               f"one with loop_yolov3.init_weights.export.")
    return obj


def load(model, path: str | Path) -> dict:
    """Copy the weights of ``path`` into ``model`` (a :class:`~loop_yolov3.detector.YOLOv3Detector`)
    in place. Every tensor must fit by name and shape, else :class:`InitWeightsError` names the
    first that does not; returns the file's ``meta``."""
    obj = read(path)
    box_rows = _box_rows(model)
    own = model.state_dict()
    problems, loaded = [], 0
    with torch.no_grad():
        for key, value in obj["state_dict"].items():
            parts = key.split(".")
            if len(parts) == 5 and parts[3] == "box_obj":
                target = own.get(".".join(parts[:3] + ["1", parts[4]]))
                if target is None or target.shape[1:] != value.shape[1:] or value.shape[0] != box_rows:
                    problems.append(key)
                    continue
                target[:box_rows].copy_(value.to(target.dtype))
            else:
                target = own.get(key)
                if target is None or target.shape != value.shape:
                    problems.append(key)
                    continue
                target.copy_(value.to(target.dtype))
            loaded += 1
    if problems:
        have = obj.get("meta", {}).get("detector", {})
        raise InitWeightsError(
            f"init_weights={str(path)!r} does not fit this detector ({len(problems)} of "
            f"{len(obj['state_dict'])} tensors, first {problems[0]!r}): the file is for "
            f"{have or 'another detector'}. Use the same variant, width_multiple, strides and "
            f"anchors_per_scale, or init_weights=null.")
    log.info("init_weights: %d tensors from %s", loaded, path)
    return obj.get("meta", {})
