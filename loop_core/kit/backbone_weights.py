"""Load a local ImageNet state dict into a detector's backbone (``backbone_weights=PATH``).

Shared by every detector plugin (and offered to third-party ones). The file is a
torchvision-style state dict of the *classification* network whose feature extractor the
detector uses (e.g. ``mobilenet_v2-b0353104.pth``); the classifier head (``classifier.*``,
``fc.*``) is ignored and a ``module.`` prefix (DataParallel) dropped.

* :func:`load_backbone_weights` matches tensors **by name** (a ``features.`` prefix stripped):
  for backbones that keep torchvision's layer names (YOLOv3's MobileNetV2 option).
* :func:`load_backbone_weights_in_order` matches tensors **in order**, checking kind and shape of
  each pair: torchvision's detection builders re-arrange the classifier's layers (SSDlite splits a
  block in two, SSD300 moves VGG's conv5 into its first extra block), so names do not survive
  but the order does.

Any mismatch is a :class:`BackboneWeightsError` that says where and how to fix it.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from loop_core.errors import UserError

HEAD_PREFIXES = ("classifier.", "fc.")


class BackboneWeightsError(UserError, ValueError):
    """A ``backbone_weights`` file that does not fit the backbone it is loaded into (one line
    from ``loop train``, no traceback)."""


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The state dict stored at ``path`` (a bare dict, or one under ``state_dict``/``model``)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise BackboneWeightsError(f"backbone_weights={str(path)!r}: no such file. Give the path of "
                                   "a torch state dict (e.g. torchvision's ImageNet weights).")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise BackboneWeightsError(f"{path}: cannot be read as a torch state dict ({exc}). Save it "
                                   "with torch.save(model.state_dict(), path).") from exc
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise BackboneWeightsError(f"{path}: holds a {type(obj).__name__}, not a state dict of "
                                   "tensors. Save it with torch.save(model.state_dict(), path).")
    return obj


def normalise_keys(state: dict[str, torch.Tensor], strip=("module.", "features.")) -> dict:
    """Drop the classifier head and strip the ``module.``/``features.`` prefixes, in that order."""
    out = {}
    for key, value in state.items():
        for prefix in strip:
            if key.startswith(prefix):
                key = key[len(prefix):]
        if key.startswith(HEAD_PREFIXES):
            continue
        out[key] = value
    return out


def load_backbone_weights(module: nn.Module, path: str | Path, what: str = "backbone") -> None:
    """Load ``path`` into ``module`` by name (after :func:`normalise_keys`); strict on names and shapes.

    :raises BackboneWeightsError: naming the missing, unexpected and mis-shaped keys (first few).
    """
    state = normalise_keys(read_state_dict(path))
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
              for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        def few(items):
            return ", ".join(items[:5]) + (f" (+{len(items) - 5} more)" if len(items) > 5 else "")
        problems = [f"{len(x)} {name}: {few(x)}" for name, x in
                    (("missing", missing), ("unexpected", unexpected), ("mis-shaped", shapes)) if x]
        raise BackboneWeightsError(
            f"backbone_weights={str(path)!r} does not fit the {what} ({'; '.join(problems)}). "
            f"Give the state dict of the matching torchvision classifier (keys may be prefixed "
            f"'features.' or 'module.'), or set backbone_weights=null.")
    module.load_state_dict(state, strict=True)


def load_backbone_weights_in_order(backbone: nn.Module, path: str | Path, what: str,
                                   skip: tuple[str, ...] = ()) -> int:
    """Copy the tensors of ``path`` in order onto ``backbone``'s state (names in ``skip`` left out).

    :return: the number of tensors copied (all of the file's, after the head is dropped).
    :raises BackboneWeightsError: more tensors in the file than in the backbone, or a pair that
        differs in kind or shape (the message names both keys and the fix).
    """
    src = [(k.removeprefix("module."), v) for k, v in read_state_dict(path).items()]
    src = [(k, v) for k, v in src if not k.startswith(HEAD_PREFIXES)]
    own = backbone.state_dict()
    dst = [k for k in own if k not in skip]
    fix = (f"Give the state dict of the torchvision classifier that {what} is built from, or set "
           f"backbone_weights=null.")
    if not src:
        raise BackboneWeightsError(f"backbone_weights={str(path)!r} holds no backbone tensors. {fix}")
    if len(src) > len(dst):
        raise BackboneWeightsError(f"backbone_weights={str(path)!r} has {len(src)} tensors but the "
                                   f"{what} backbone has only {len(dst)}. {fix}")
    for (k_src, v), k_dst in zip(src, dst):
        kind_src, kind_dst = k_src.rsplit(".", 1)[-1], k_dst.rsplit(".", 1)[-1]
        if kind_src != kind_dst or v.shape != own[k_dst].shape:
            raise BackboneWeightsError(
                f"backbone_weights={str(path)!r} does not fit the {what} backbone: file tensor "
                f"{k_src} {tuple(v.shape)} falls on {k_dst} {tuple(own[k_dst].shape)}. {fix}")
    new = dict(own)
    for (_, v), k_dst in zip(src, dst):
        new[k_dst] = v.to(own[k_dst].dtype)
    backbone.load_state_dict(new, strict=True)
    return len(src)
