"""LOOP's class groupings as a detector head uses them (``detector.class_groups``).

The core resolves the option value ``loop`` to two groupings of the expanded classes, the part
and the heading bin of each (``loop_core.model_io.resolve_class_groups``); a head that adds one
logit per group to each class's own (``loop_yolov3``, ``loop_ssd``) indexes them with
:func:`group_index` (and adds them with :func:`add_group_logits`).
"""

from __future__ import annotations

import torch


def group_index(class_groups, num_classes: int) -> torch.Tensor:
    """``(F, C)`` int64: grouping ``f``'s column of each class in the group logits (the groupings'
    group ids offset so that they follow each other); ``(0, C)`` without groupings.

    :param class_groups: ``None`` or ``F`` lists of ``num_classes`` non-negative group ids.
    :raises ValueError: the unresolved value ``loop``, or a grouping of the wrong length.
    """
    if class_groups is None or len(class_groups) == 0:
        return torch.zeros(0, num_classes, dtype=torch.long)
    if isinstance(class_groups, str):
        raise ValueError(f"detector.class_groups={class_groups!r} reached the model unresolved: "
                         "the core replaces 'loop' by LOOP's groupings when it builds the detector "
                         "(loop_core.model_io.build_detector); calling the factory yourself, pass "
                         "loop_core.model_io.resolve_class_groups(cfg, codec)")
    rows, offset = [], 0
    for f, groups in enumerate(class_groups):
        g = torch.as_tensor(list(groups), dtype=torch.long)
        if g.ndim != 1 or len(g) != num_classes or (g < 0).any():
            raise ValueError(f"detector.class_groups[{f}] must list {num_classes} non-negative "
                             f"group ids (one per class), got {len(g)} entries")
        rows.append(g + offset)
        offset += int(g.max()) + 1
    return torch.stack(rows)


def add_group_logits(own: torch.Tensor, groups: torch.Tensor, index, dim: int = -1) -> torch.Tensor:
    """``own + sum_f groups.index_select(dim, index[f])``: each class's logit with its groups'
    added.

    :param own: the classes' own logits (no background column), the ``C`` classes along ``dim``.
    :param groups: one logit per group, the ``G`` groups along ``dim``, the other dimensions as
        ``own``'s.
    :param index: ``(F, C)`` from :func:`group_index` (or its ``F`` rows).
    """
    return own + sum(groups.index_select(dim, row) for row in index)
