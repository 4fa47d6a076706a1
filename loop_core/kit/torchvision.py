"""For plugins that wrap a torchvision detector: its class 0 is the background, LOOP's is not.

LOOP's detector contract numbers the (expanded) classes ``0..num_classes-1``; torchvision's
detection models are built with ``num_classes + 1`` and reserve label 0 for the background.
:func:`register_generator_state` keeps a generator's fitted sizes (anchors, default boxes) as
state saved with the weights.
"""

from __future__ import annotations

from functools import partial

import torch


def to_torchvision_targets(targets, num_classes: int) -> list[dict]:
    """LOOP targets -> torchvision's: labels shifted past the background, boxes float32 ``(N,4)``.

    :raises ValueError: a label outside ``0..num_classes-1``.
    """
    shifted = []
    for t in targets:
        labels = t["labels"].to(torch.int64)
        if len(labels) and (labels.min() < 0 or labels.max() >= num_classes):
            raise ValueError(f"target labels must be in 0..{num_classes - 1}")
        shifted.append({"boxes": t["boxes"].to(torch.float32).reshape(-1, 4),
                        "labels": labels + 1})
    return shifted


def from_torchvision_outputs(outputs) -> list[dict]:
    """torchvision's per-image outputs -> LOOP's (labels back to ``0..num_classes-1``)."""
    return [{"boxes": o["boxes"], "labels": o["labels"] - 1, "scores": o["scores"]}
            for o in outputs]


def register_generator_state(module: torch.nn.Module, name: str, values, use: str) -> None:
    """Keep the sizes of a torchvision box generator as ``module``'s state, saved with its
    weights.

    Registers the buffers ``name`` (``values``, float64) and ``name + "_fitted"`` (``False``: set
    it when the values are fitted) and two load hooks. Before a load, a state dict without them
    (a checkpoint saved before they were state, trained with the values the model was built with)
    gets the module's own; after it, ``getattr(module, use)()`` puts the loaded values into the
    generator. The hooks are partials of module-level functions, so the model pickles
    (``train.processes`` starts its ranks with ``spawn``).
    """
    names = (name, name + "_fitted")
    module.register_buffer(names[0], torch.tensor(values, dtype=torch.float64))
    module.register_buffer(names[1], torch.tensor(False))
    module.register_load_state_dict_pre_hook(partial(_keep_state_a_checkpoint_lacks,
                                                     names=names))
    module.register_load_state_dict_post_hook(partial(_use_state_after_load, use=use))


def _keep_state_a_checkpoint_lacks(module, state_dict, prefix, *args, names) -> None:
    for name in names:
        state_dict.setdefault(prefix + name, getattr(module, name).clone())


def _use_state_after_load(module, incompatible_keys, *, use: str) -> None:
    getattr(module, use)()
