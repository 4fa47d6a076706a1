"""For plugins that wrap a torchvision detector: its class 0 is the background, LOOP's is not.

LOOP's detector contract numbers the (expanded) classes ``0..num_classes-1``; torchvision's
detection models are built with ``num_classes + 1`` and reserve label 0 for the background.
:func:`register_generator_state` keeps a generator's fitted sizes (anchors, default boxes) as
state saved with the weights; :class:`FitsGeneratorSizes` fits them once to the training boxes.
"""

from __future__ import annotations

from functools import partial

import numpy as np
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


class FitsGeneratorSizes:
    """The ``prepare`` of a detector whose box generator's sizes (its
    :func:`register_generator_state` state ``generator_state``) are fitted to the training boxes,
    once, at the size of the images it trains on.

    The detector sets ``fits_generator`` (``True`` for ``auto`` in its config) and gives
    ``fit_generator(wh, image_hw)`` (fit and use the sizes for boxes ``wh`` ``(N, 2)`` pixels of
    images ``(H, W)``) and ``generator_sizes()`` (the sizes in use, as plain values); its
    training ``forward`` calls :meth:`prepare_on_first_batch`.
    """

    generator_state: str = ""
    fits_generator: bool = False
    _pending_wh = None

    def prepare(self, train_boxes_wh, image_hw=None):
        """Fit the generator's sizes to the training boxes (an ``auto`` config; call once before
        training).

        :param train_boxes_wh: ``(N, 2)`` widths and heights of the training AABBs, in pixels.
        :param image_hw: ``(H, W)`` of their images; ``None``: the fit waits for the first
            training batch and takes its first image's size (one camera).
        :return: the sizes in use, or ``None`` while the fit waits. Sizes given in the config,
            fitted before or loaded from a checkpoint are kept.
        """
        fitted = getattr(self, self.generator_state + "_fitted")
        if not self.fits_generator or bool(fitted):
            return self.generator_sizes()
        wh = np.asarray(train_boxes_wh, dtype=np.float64).reshape(-1, 2)
        wh = wh[(wh > 0).all(1)]
        if image_hw is None:
            self._pending_wh = wh
            return None
        self.fit_generator(wh, tuple(float(v) for v in image_hw))
        fitted.fill_(True)
        self._pending_wh = None
        return self.generator_sizes()

    def prepare_on_first_batch(self, images) -> None:
        """The fit that :meth:`prepare` left waiting for an image size, on ``images[0]``'s."""
        if self._pending_wh is not None:
            self.prepare(self._pending_wh, tuple(images[0].shape[-2:]))
