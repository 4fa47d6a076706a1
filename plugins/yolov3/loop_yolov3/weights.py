"""Load a local ImageNet state dict into a detector's backbone (``backbone_weights=PATH``).

The file is a torchvision-style state dict of the classification network (for example
``mobilenet_v2-b0353104.pth``). Keys may carry a ``module.`` prefix (saved from DataParallel) and a
``features.`` prefix (the torchvision classifier's name of its feature extractor); the
classifier head (``classifier.*``, ``fc.*``) is ignored. Every other tensor must land in the
backbone with the same name and shape, else :class:`BackboneWeightsError` says what differs.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

HEAD_PREFIXES = ("classifier.", "fc.")


class BackboneWeightsError(ValueError):
    """A ``backbone_weights`` file that does not fit the backbone it is loaded into."""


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
