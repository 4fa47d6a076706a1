"""Build a LOOP model (detector plugin + codec + wrapper) from a config or from a checkpoint.

A checkpoint carries ``meta``: the detector's name and config, the codec's step and symmetry
orders, the class table and the wrapper config, so ``loop predict``/``eval``/``export`` rebuild
the model from the checkpoint alone.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch

from loop_core.codec import AngleCodec
from loop_core.data.model import ClassInfo, Dataset
from loop_core.registry import config_dict
from loop_core.wrapper import LoopWrapper, WrapperConfig


def to_plain(cfg) -> dict:
    """An OmegaConf node (or mapping, dataclass, ``None``) as a plain, resolved dict."""
    return config_dict(cfg, resolve=True)


def make_codec(classes: list[ClassInfo], codec_cfg) -> AngleCodec:
    """The codec of ``conf/codec/*.yaml`` for a class table (symmetry from it when enabled)."""
    codec_cfg = to_plain(codec_cfg)
    symmetry = [c.symmetry for c in classes] if codec_cfg.get("use_symmetry", True) else None
    return AngleCodec(len(classes), step_deg=float(codec_cfg["angle_step"]), symmetry=symmetry)


def make_wrapper(classes: list[ClassInfo], codec: AngleCodec, wrapper_cfg=None,
                 overrides=None) -> LoopWrapper:
    """The wrapper of ``wrapper_cfg`` (``conf/wrapper/*.yaml``), with ``overrides`` on top."""
    base, over = to_plain(wrapper_cfg), to_plain(overrides)
    config = {**base, **over}
    if isinstance(base.get("pose"), dict) and isinstance(over.get("pose"), dict):
        config["pose"] = {**base["pose"], **over["pose"]}  # `wrapper.pose.enabled=false` keeps the rest
    return LoopWrapper(codec, [c.ratio for c in classes], WrapperConfig(**config))


#: The value of a detector's ``class_groups`` option that the core fills in (hookspecs).
LOOP_CLASS_GROUPS = "loop"


def resolve_class_groups(detector_cfg: dict, codec: AngleCodec) -> dict:
    """``detector_cfg`` with ``class_groups: loop`` replaced by LOOP's two groupings of the
    expanded classes: ``[base class of each expanded id, bin of each expanded id]`` (lists of
    ``codec.num_expanded`` ints). Other values, and configs without the key, are returned as they
    are. A detector that shares logits within a group uses it (``loop_yolov3``)."""
    if detector_cfg.get("class_groups") != LOOP_CLASS_GROUPS:
        return detector_cfg
    return {**detector_cfg, "class_groups": [codec.base_class.tolist(), codec.bin_index.tolist()]}


def build_detector(detector_cfg, codec: AngleCodec) -> torch.nn.Module:
    """The plugin's model for ``codec.num_expanded`` classes (``detector_cfg.name`` picks the
    plugin; ``class_groups: loop`` is resolved with :func:`resolve_class_groups`)."""
    from loop_core.plugins import default_registry

    detector_cfg = resolve_class_groups(to_plain(detector_cfg), codec)
    num_expanded = codec.num_expanded
    entry = default_registry().get(detector_cfg["name"])
    if entry.kind != "detector":
        raise ValueError(f"{entry.name!r} is a {entry.kind}, not a detector: it cannot be trained "
                         f"with `loop train`; use it in `loop eval`/`loop compare` as it is")
    return entry.factory(num_expanded, detector_cfg)


def make_meta(detector_cfg, codec: AngleCodec, classes: list[ClassInfo], wrapper: LoopWrapper) -> dict:
    return {
        "detector": to_plain(detector_cfg),
        "codec": {"step_deg": codec.step_deg, "symmetry": list(map(int, codec.symmetry))},
        "classes": [asdict(c) for c in classes],
        "wrapper": asdict(wrapper.config),
    }


def load_model(checkpoint: str | Path, wrapper_overrides=None):
    """``(model in eval mode, wrapper, meta)`` from a checkpoint written by ``loop train``
    (the wrapper carries the checkpoint's pose stage when it has one).

    :param wrapper_overrides: wrapper options to change at inference (e.g. ``{"nms":
        "per_expanded_class"}`` for the ablation); the rest come from the checkpoint.
    """
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}; train one with `loop train out=...`")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    meta = ckpt["meta"]
    classes = [ClassInfo(**c) for c in meta["classes"]]
    codec = AngleCodec(len(classes), step_deg=meta["codec"]["step_deg"],
                       symmetry=meta["codec"]["symmetry"])
    wrapper = make_wrapper(classes, codec, meta["wrapper"], wrapper_overrides)
    wrapper.attach_pose(ckpt.get("pose"))
    model = build_detector(meta["detector"], codec)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, wrapper, meta


def classes_of(meta: dict) -> list[ClassInfo]:
    return [ClassInfo(**c) for c in meta["classes"]]


def training_boxes_wh(dataset: Dataset, wrapper: LoopWrapper, threshold: float) -> "torch.Tensor":
    """``(N, 2)`` widths and heights of every training AABB (for anchor k-means)."""
    import numpy as np

    sizes = []
    for _, frame in dataset.frames():
        frame = frame.visible(threshold)
        if len(frame):
            aabb, _ = wrapper.encode_targets(frame.obb, frame.cls)
            sizes.append(aabb[:, 2:] - aabb[:, :2])
    return np.concatenate(sizes) if sizes else np.zeros((0, 2))
