"""The fixture plugin's tiny FCOS (tests/fixture_plugin) for the tests that train one: registered
under a test module's own name, and its codec, wrapper and meta on a toy dataset
(``loop_core.kit.testing.make_toy_dataset``, the ``pair`` layout; conftest's ``training_toy``)."""

from __future__ import annotations

from loop_core.data.model import Dataset


def register_fcos_tiny(name: str) -> None:
    """Register the fixture plugin's FCOS detector under ``name`` in the default registry (once
    per process) and train on 2 torch threads: what the training tests share."""
    import torch
    from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny

    from loop_core.plugins import default_registry

    registry = default_registry()
    if name not in registry:
        registry.add(name, build_fcos_tiny, CONFIG)
    torch.set_num_threads(2)


def fcos_tiny_setup(toy: Dataset, name: str, step: float = 30.0):
    """``(codec, wrapper, meta)`` for the fixture FCOS detector registered as ``name`` on ``toy``
    (angle step ``step`` degrees, every score kept): what the training tests build a model from."""
    from loop_fcos_tiny.plugin import CONFIG

    from loop_core.codec import AngleCodec
    from loop_core.model_io import make_meta
    from loop_core.wrapper import LoopWrapper

    codec = AngleCodec(toy.num_classes, step_deg=step, symmetry=toy.symmetry)
    wrapper = LoopWrapper(codec, toy.ratios, {"score_threshold": 0.0})
    meta = make_meta({**CONFIG, "name": name, "kind": "detector"}, codec, toy.classes, wrapper)
    return codec, wrapper, meta


def train_one_epoch(root, name: str, **train_options):
    """``(toy, train config, out folder)``: the fixture FCOS registered as ``name`` trained one
    epoch on a 6-frame ``pair`` toy dataset written under ``root`` (two validation frames;
    ``train_options`` over :class:`~loop_core.train.TrainConfig`'s): a real checkpoint for the
    tests of the end of training's checks."""
    import sys
    from pathlib import Path

    from tests import FIXTURE_PLUGIN

    sys.path.insert(0, str(FIXTURE_PLUGIN))
    import torch
    from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny

    from loop_core import train
    from loop_core.kit.testing import make_toy_dataset

    register_fcos_tiny(name)
    toy = make_toy_dataset(Path(root) / "toy", frames=6, layout="pair")
    codec, wrapper, meta = fcos_tiny_setup(toy, name, 30.0)
    cfg = train.TrainConfig(epochs=1, batch_size=2, val_fraction=0.5, val_max_frames=2,
                            **train_options)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    out = Path(root) / "model"
    train.fit(model, wrapper, toy, cfg, out, meta, progress=False, log=lambda *_: None)
    return toy, cfg, out
