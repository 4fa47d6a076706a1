"""Helpers for testing plugins (ours and third parties'): tiny detection data, the detection
contract, the typed contracts of ``loop_core.contracts``, a format's round trip.

Importing this module has no side effects; it needs torch (a detector plugin's own dependency).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import numpy as np


def registry_entry(plugin_module, name: str):
    """The registry entry ``name`` as ``plugin_module`` registers it through the
    ``loop_register_plugins`` hook, without loading the other installed plugins' entry points."""
    from loop_core.plugins import build_registry, make_plugin_manager

    pm = make_plugin_manager(load_entry_points=False)
    pm.register(plugin_module)
    return build_registry(pm, store_configs=False).get(name)


def installed_entry(name: str):
    """The registry entry ``name`` as the installed entry points provide it (``loop plugins``)."""
    from loop_core.plugins import build_registry, make_plugin_manager

    return build_registry(make_plugin_manager(), store_configs=False).get(name)


@contextmanager
def torch_threads(count: int = 1) -> Iterator[None]:
    """Run the block with ``count`` torch threads (one by default: on a loaded 2-core machine two
    OpenMP threads spin-wait and run many times slower), then restore the previous count."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def rectangles(n: int, h: int = 96, w: int = 128, num_classes: int = 3, seed: int = 0,
               size: tuple[int, int] = (20, 48)):
    """``n`` grey images with 1-2 coloured rectangles each; the colour is the class.

    :param size: ``(low, high)`` side lengths of the rectangles in pixels.
    :return: ``(images, targets)`` in torchvision's detection contract: float32 ``(3,h,w)``
        tensors in ``[0,1]`` and ``{"boxes": (N,4) xyxy, "labels": (N,) int64}`` dicts.
    """
    import torch

    rng = np.random.default_rng(seed)
    colours = np.random.default_rng(99).uniform(0, 1, (num_classes, 3))
    images, targets = [], []
    for _ in range(n):
        img = np.full((3, h, w), 0.4)
        boxes, labels = [], []
        for _ in range(rng.integers(1, 3)):
            c = int(rng.integers(num_classes))
            bw, bh = rng.integers(size[0], size[1], 2)
            x, y = rng.integers(0, w - bw), rng.integers(0, h - bh)
            img[:, y:y + bh, x:x + bw] = colours[c][:, None, None]
            boxes.append([x, y, x + bw, y + bh])
            labels.append(c)
        images.append(torch.tensor(img, dtype=torch.float32))
        targets.append({"boxes": torch.tensor(boxes, dtype=torch.float32),
                        "labels": torch.tensor(labels, dtype=torch.int64)})
    return images, targets


def check_detections(outputs, images, num_classes: int, max_detections: int,
                     require_detections: bool = True) -> None:
    """Assert that eval-mode outputs follow LOOP's detection contract (``loop_core.hookspecs``).

    Per image: ``boxes (n,4)`` float32 xyxy inside the input image (``x2 >= x1``, ``y2 >= y1``),
    ``labels (n,)`` int64 in ``0..num_classes-1``, ``scores (n,)``, and ``n <= max_detections``
    (``n > 0`` too when ``require_detections``).
    """
    import torch

    assert len(outputs) == len(images), f"{len(outputs)} outputs for {len(images)} images"
    for det, img in zip(outputs, images):
        n = len(det["boxes"])
        assert n <= max_detections, f"{n} detections, more than {max_detections}"
        assert n > 0 or not require_detections, "no detection"
        assert det["boxes"].shape == (n, 4) and det["boxes"].dtype == torch.float32
        assert det["labels"].shape == (n,) and det["labels"].dtype == torch.int64
        assert det["scores"].shape == (n,)
        if n:
            assert det["labels"].min() >= 0 and det["labels"].max() < num_classes
            h, w = img.shape[-2:]
            b = det["boxes"]
            assert b[:, 0].min() >= 0 and b[:, 1].min() >= 0
            assert b[:, 2].max() <= w and b[:, 3].max() <= h
            assert torch.all(b[:, 2:] >= b[:, :2])


def check_backbone_freezes(model, images, targets) -> None:
    """Assert that ``model.backbone_parameters()`` is a proper subset of the parameters and that
    one SGD step with those frozen moves the rest but not them (the paper's frozen epochs)."""
    import torch

    ids = {id(p) for p in model.backbone_parameters()}
    assert ids and ids < {id(p) for p in model.parameters()}
    for p in model.backbone_parameters():
        p.requires_grad_(False)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    sum(model(images, targets).values()).backward()
    opt.step()
    named = dict(model.named_parameters())
    assert all(torch.equal(before[n], p) for n, p in named.items() if id(p) in ids)
    assert any(not torch.equal(before[n], p) for n, p in named.items() if id(p) not in ids)


def check_contract(obj, kind: str = "detector") -> None:
    """Assert that ``obj`` meets the typed contract of its kind (``loop_core.contracts``):
    ``detector``, ``baseline`` or ``format``; the message lists what it lacks."""
    from loop_core import contracts

    checks = {"detector": contracts.check_detector, "baseline": contracts.check_baseline,
              "format": contracts.check_format}
    if kind not in checks:
        raise ValueError(f"kind must be one of {sorted(checks)}, got {kind!r}")
    problems = checks[kind](obj)
    assert not problems, f"{type(obj).__name__} does not meet the {kind} contract: {problems}"


def check_format_round_trip(fmt, dataset, folder) -> None:
    """Assert that a dataset format writes ``dataset`` into ``folder``, claims that folder with
    its ``sniff`` (when it has one), and reads back the same classes, frames and boxes."""
    from pathlib import Path

    from loop_core import contracts

    check_contract(fmt, "format")
    fmt.write(dataset, folder)
    if callable(getattr(fmt, "sniff", None)):
        assert contracts.format_sniffs(fmt, Path(folder)), f"{fmt.name} does not claim {folder}"
    back = fmt.read(folder)
    assert back.class_names == dataset.class_names
    assert [s.name for s in back.scenes] == [s.name for s in dataset.scenes]
    for a, b in zip(dataset.scenes, back.scenes):
        assert len(a) == len(b), f"scene {a.name}: {len(a)} frames written, {len(b)} read"
        for fa, fb in zip(a.frames, b.frames):
            assert np.array_equal(fa.cls, fb.cls) and np.allclose(fa.obb, fb.obb, atol=1e-6)
