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
from loop_core.errors import CheckpointError
from loop_core.registry import config_dict
from loop_core.wrapper import LoopWrapper, WrapperConfig


def to_plain(cfg) -> dict:
    """An OmegaConf node (or mapping, dataclass, ``None``) as a plain, resolved dict."""
    return config_dict(cfg, resolve=True)


def make_codec(classes: list[ClassInfo], codec_cfg) -> AngleCodec:
    """The codec of ``conf/codec/*.yaml`` for a class table (symmetry from it when enabled)."""
    from loop_core.errors import ConfigError

    codec_cfg = to_plain(codec_cfg)
    symmetry = [c.symmetry for c in classes] if codec_cfg.get("use_symmetry", True) else None
    step = codec_cfg.get("angle_step")
    if isinstance(step, bool) or not isinstance(step, (int, float)):
        raise ConfigError(f"codec.angle_step={step!r}: expected a number of degrees, e.g. 10")
    try:
        return AngleCodec(len(classes), step_deg=float(step), symmetry=symmetry)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"codec.angle_step={step!r}: {exc}") from None


def make_wrapper(classes: list[ClassInfo], codec: AngleCodec, wrapper_cfg=None,
                 overrides=None, shape_modes: dict | None = None) -> LoopWrapper:
    """The wrapper of ``wrapper_cfg`` (``conf/wrapper/*.yaml``), with ``overrides`` on top, and
    the classes' shapes of a model's ``meta["shape_modes"]`` (``None``: the class ratios).

    :raises ValueError: ``shape_modes`` not :meth:`ShapeModes.to_state`'s form for ``classes``.
    """
    from loop_core.errors import ConfigError
    from loop_core.shape_modes import ShapeModes

    base, over = to_plain(wrapper_cfg), to_plain(overrides)
    config = {**base, **over}
    for stage in ("pose", "boxes"):  # `wrapper.pose.enabled=false` keeps the rest of the node
        if isinstance(base.get(stage), dict) and isinstance(over.get(stage), dict):
            config[stage] = {**base[stage], **over[stage]}
    try:
        wrapper_config = WrapperConfig(**config)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"wrapper: {exc}") from None
    modes = None if shape_modes is None else ShapeModes.from_state(shape_modes, len(classes))
    return LoopWrapper(codec, [c.ratio for c in classes], wrapper_config, modes)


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


#: What :func:`read_checkpoint` expects, in its error messages.
EXPECTED = "a LOOP checkpoint (.ckpt written by `loop train`: a dict with 'model' and 'meta')"


def read_checkpoint(path: str | Path, keys=("model", "meta")) -> dict:
    """The dict of a LOOP checkpoint, loaded without running any code.

    ``torch.load(..., weights_only=True)`` unpickles only tensors and plain containers, so a
    crafted pickle (``os.system`` in ``__reduce__``) is refused instead of run. Anything that is
    not a LOOP checkpoint (no file, empty, garbage, another tool's pickle, a dict without
    ``keys``) raises :class:`~loop_core.errors.CheckpointError` with one line naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint (expected {EXPECTED}; train one with "
                              "`loop train out=...`)")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty file, not {EXPECTED}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError, RuntimeError (not a zip), EOFError, ...
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if "weights_only" in str(exc) or "Unsupported global" in str(exc):
            reason = "it holds Python objects that a checkpoint never holds (refused unloaded)"
        raise CheckpointError(f"{path}: not {EXPECTED}: {reason[:200]}") from None
    missing = [k for k in keys if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        what = f"a {type(ckpt).__name__}" if not isinstance(ckpt, dict) else \
            f"a dict without {missing}"
        raise CheckpointError(f"{path}: not {EXPECTED}: it is {what}")
    return ckpt


def load_model(checkpoint: str | Path, wrapper_overrides=None, device=None):
    """``(model in eval mode, wrapper, meta)`` from a checkpoint written by ``loop train``
    (the wrapper carries the checkpoint's box and pose stages when it has them).

    :param wrapper_overrides: wrapper options to change at inference (e.g. ``{"nms":
        "per_expanded_class"}`` for the ablation); the rest come from the checkpoint.
    :param device: where the model runs (``auto``, ``cpu``, ``cuda``, ``cuda:N``; default: the
        process's device, :mod:`loop_core.device`). The checkpoint is read onto the CPU whatever
        device trained it (``meta["trained_on"]``), then the model is moved.
    """
    from loop_core import device as devices

    path = Path(checkpoint)
    ckpt = read_checkpoint(path)
    meta = ckpt["meta"]
    try:
        classes = [ClassInfo(**c) for c in meta["classes"]]
        codec = AngleCodec(len(classes), step_deg=meta["codec"]["step_deg"],
                           symmetry=meta["codec"]["symmetry"])
        meta["detector"]["name"], meta["wrapper"]
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: not {EXPECTED}: its 'meta' is incomplete or invalid "
                              f"({type(exc).__name__}: {exc})") from None
    try:
        wrapper = make_wrapper(classes, codec, meta["wrapper"], wrapper_overrides,
                               meta.get("shape_modes"))
    except ValueError as exc:
        raise CheckpointError(f"{path}: its 'meta' has {exc}: not what `loop train` writes; "
                              f"train the model again, or use another checkpoint") from None
    pose = ckpt.get("pose")
    if pose is not None:
        problem = pose_state_problem(pose, len(classes))
        if problem:
            raise CheckpointError(f"{path}: its pose templates ('pose') {problem}: not what "
                                  f"`loop train` writes; train the model again, or use another "
                                  f"checkpoint")
    wrapper.attach_pose(pose)
    if ckpt.get("boxes") is not None:
        try:
            wrapper.attach_boxes(ckpt["boxes"])
        except ValueError as exc:
            raise CheckpointError(f"{path}: its box stage ('boxes') {exc}: not what `loop train` "
                                  f"writes; train the model again, or use another checkpoint"
                                  ) from None
        wrapper.boxes.to(devices.resolve(device))
    # the starting weights a detector was trained from (``init_weights``) are replaced by the
    # checkpoint's: not read again (the file may be gone)
    model = build_detector({k: v for k, v in meta["detector"].items() if k != "init_weights"},
                           codec)
    model.load_state_dict(ckpt["model"])
    model.to(devices.resolve(device))
    model.eval()
    return model, wrapper, meta


def pose_state_problem(state, num_classes: int) -> str | None:
    """What is wrong with a pose stage's templates as read from a file (a checkpoint's
    ``pose`` entry, an export's ``.pose.npz``: :func:`loop_core.pose.stage.templates_state`),
    or ``None``: one template or ``None`` per class, each channel a stack of
    ``len(pose.align.LEVELS)`` finite ``(H, W)`` images over finite ``(H, W)`` weights, at
    most :data:`~loop_core.pose.options.MAX_TEMPLATE_SIDE` a side, its top face's sides finite
    and positive. Checked before the pose stage is built, so that a
    crafted file is one error naming it, not a ``KeyError`` or a NaN score later."""
    import math

    import numpy as np

    from loop_core.pose.align import LEVELS
    from loop_core.pose.options import MAX_TEMPLATE_SIDE
    from loop_core.pose.stage import STATE_VERSION

    if not isinstance(state, dict):
        return f"are a {type(state).__name__}, not a mapping"
    if state.get("version") != STATE_VERSION:
        return f"have version {state.get('version')!r}, not {STATE_VERSION}"
    parts = state.get("templates")
    if not isinstance(parts, (list, tuple)) or len(parts) != num_classes:
        return (f"hold {type(parts).__name__ if not isinstance(parts, (list, tuple)) else len(parts)}"
                f" templates, not a list of one per class ({num_classes})")
    off = state.get("off", [])
    if not isinstance(off, (list, tuple)) or not all(
            isinstance(c, int) and not isinstance(c, bool) and 0 <= c < num_classes for c in off):
        return f"list parts off {off!r}, not class indices under {num_classes}"
    for c, part in enumerate(parts):
        if part is None:
            continue
        if not isinstance(part, dict):
            return f"hold a {type(part).__name__} for class {c}, not a template"
        missing = [k for k in ("intensity", "edges", "w_intensity", "w_edges", "top_w", "top_h")
                   if k not in part]
        if missing:
            return f"lack {', '.join(missing)} in class {c}'s template"
        try:
            arrays = {k: np.asarray(part[k], dtype=np.float32) for k in
                      ("intensity", "edges", "w_intensity", "w_edges")}
            sides = {k: float(part[k]) for k in ("top_w", "top_h")}
            if part.get("length_px") is not None:
                sides["length_px"] = float(part["length_px"])
        except (TypeError, ValueError) as exc:
            return f"hold a value that is no number in class {c}'s template ({exc})"
        shape = arrays["w_intensity"].shape
        if len(shape) != 2 or min(shape) < 4:
            return f"hold weights of shape {shape} in class {c}'s template, not (H, W) of 4 px or more"
        if max(shape) > MAX_TEMPLATE_SIDE:
            return (f"hold a {shape[1]}x{shape[0]} template for class {c}: over the limit of "
                    f"{MAX_TEMPLATE_SIDE} px a side (what wrapper.pose.learn can make; its cost "
                    f"per detection grows with its area)")
        for key in ("intensity", "edges"):
            if arrays[key].shape != (len(LEVELS), *shape):
                return (f"hold {key} of shape {arrays[key].shape} in class {c}'s template, not "
                        f"{(len(LEVELS), *shape)} (one image per level over its weights' shape)")
        if arrays["w_edges"].shape != shape:
            return f"hold w_edges of shape {arrays['w_edges'].shape} in class {c}'s template, not {shape}"
        for key, value in arrays.items():
            if not np.isfinite(value).all():
                return f"hold a value that is not finite in class {c}'s {key}"
        for key, value in sides.items():
            if not math.isfinite(value) or value <= 0:
                return f"hold {key}={value} in class {c}'s template, not a finite size > 0"
    return None


def classes_of(meta: dict) -> list[ClassInfo]:
    return [ClassInfo(**c) for c in meta["classes"]]


def check_class_table(meta: dict, dataset: Dataset, checkpoint: str | Path) -> None:
    """Refuse to score a checkpoint on a dataset whose class table differs (names, in order):
    predictions carry class *indices*, so another table would match classes by position."""
    mine = [c["name"] for c in meta["classes"]]
    if mine != dataset.class_names:
        raise CheckpointError(
            f"{checkpoint} was trained on classes {mine}, but {dataset.root} has classes "
            f"{dataset.class_names}: their indices do not match (fix: evaluate on the dataset "
            f"the model was trained for, or train one on this dataset)")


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
