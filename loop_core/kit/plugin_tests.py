"""The tests every detector plugin passes, as one class to subclass in the plugin's own tests.

A plugin's test module names its plugin and says how to build a small model and its data; pytest
then runs the shared tests for it (the bundled plugins' tests do exactly this)::

    from loop_core.kit.plugin_tests import DetectorPluginTests

    class TestDetectorContract(DetectorPluginTests):
        name, module, distribution = "mydet", "loop_mydet.plugin", "loop-mydet"

        def build(self, entry, num_classes=3, **options):
            return entry.factory(num_classes, {**entry.config, "input_size": 64, **options})

        def samples(self, n, num_classes=3, seed=0):
            return rectangles(n, 48, 64, num_classes, seed)

The class is not collected itself (its name does not start with ``Test``). Needs pytest and
torch; importing it has no side effects.
"""

from __future__ import annotations

import importlib

import pytest

from loop_core.kit.testing import (check_backbone_freezes, check_contract, check_detections,
                                   installed_entry, registry_entry, torch_threads)


class DetectorPluginTests:
    """The shared tests of a detector plugin: its entry point, its registry entry and options,
    the typed contract, eval-mode detections, a few training steps, frozen backbone.

    Set ``name`` (the registry name), ``module`` (the module with ``loop_register_plugins``),
    ``distribution`` (the installed distribution), and override :meth:`build` and
    :meth:`samples`. ``eval_sizes``: the ``(H, W)`` of the two images of one eval batch (two
    sizes: a detector must take images of any size); ``detects_at_random``: whether an untrained
    model at ``score_threshold=0`` returns at least one box per image.
    """

    name: str = ""
    module: str = ""
    distribution: str = ""
    eval_sizes: tuple = ((96, 128), (150, 70))
    detects_at_random: bool = True
    #: the training losses' names, and the training check: ``train_steps`` steps on
    #: ``train_images`` images with ``optimizer`` (``sgd``: momentum 0.9; ``adam``) at ``lr``
    #: bring the mean loss of the last three steps under ``loss_drop`` of the first three's
    loss_keys: frozenset = frozenset()
    train_steps: int = 10
    train_images: int = 2
    optimizer: str = "sgd"
    lr: float = 0.02
    loss_drop: float = 0.7

    def build(self, entry, num_classes: int = 3, **options):
        """A small model of the plugin with ``options`` over ``entry.config``."""
        raise NotImplementedError

    def samples(self, n: int, num_classes: int = 3, seed: int = 0):
        """``(images, targets)`` of ``n`` small training images
        (:func:`~loop_core.kit.testing.rectangles`)."""
        raise NotImplementedError

    @pytest.fixture(autouse=True)
    def _one_thread(self):
        with torch_threads(1):
            yield

    @pytest.fixture(scope="class")
    @classmethod
    def entry(cls):
        """The registry entry, through the hook, without importing the other installed plugins."""
        return registry_entry(importlib.import_module(cls.module), cls.name)

    def test_the_entry_point_registers_it(self):
        entry = installed_entry(self.name)
        assert entry.module == self.module and entry.distribution == self.distribution

    def test_registered_with_every_option(self, entry):
        config = importlib.import_module(self.module).CONFIG
        assert entry.kind == "detector" and set(config) <= set(entry.config)
        assert entry.config["pretrained"] is False and entry.config["backbone_weights"] is None
        with pytest.raises(ValueError, match="unknown detector option"):
            entry.factory(3, {**entry.config, "no_such_option": 3})

    def test_meets_the_typed_contract(self, entry):
        check_contract(self.build(entry), "detector")

    def test_eval_output_follows_the_contract(self, entry):
        import torch

        torch.manual_seed(0)
        model = self.build(entry, num_classes=4, score_threshold=0.0, max_detections=9).eval()
        images = [torch.rand(3, *size) for size in self.eval_sizes]
        with torch.no_grad():
            out = model(images)
        check_detections(out, images, num_classes=4, max_detections=9,
                         require_detections=self.detects_at_random)

    def test_training_steps_lower_the_loss(self, entry):
        import numpy as np
        import torch

        torch.manual_seed(0)
        model = self.build(entry).train()
        images, targets = self.samples(self.train_images)
        opt = (torch.optim.Adam(model.parameters(), lr=self.lr) if self.optimizer == "adam" else
               torch.optim.SGD(model.parameters(), lr=self.lr, momentum=0.9))
        totals = []
        for _ in range(self.train_steps):
            losses = model(images, targets)
            assert set(losses) == set(self.loss_keys)
            total = sum(losses.values())
            assert torch.isfinite(total)
            opt.zero_grad()
            total.backward()
            opt.step()
            totals.append(total.item())
        assert np.mean(totals[-3:]) < self.loss_drop * np.mean(totals[:3])

    def test_pickles_for_training_processes(self, entry):
        """``train.processes`` starts its ranks with ``spawn``: the model travels pickled (no
        lambdas or local functions in it) and comes back with the same state."""
        import pickle

        import torch

        torch.manual_seed(0)
        model = self.build(entry)
        # the bytes this test has just made, in memory: what spawn sends its ranks, never a file
        copy = pickle.loads(pickle.dumps(model))
        mine, theirs = model.state_dict(), copy.state_dict()
        assert list(mine) == list(theirs)
        assert all(torch.equal(mine[k], theirs[k]) for k in mine)

    def test_frozen_backbone_does_not_move(self, entry):
        import torch

        torch.manual_seed(0)
        check_backbone_freezes(self.build(entry).train(), *self.samples(2))


class TorchvisionDetectorTests(DetectorPluginTests):
    """:class:`DetectorPluginTests` and what a plugin that wraps a torchvision detector
    (``loop_core.kit.torchvision``, its ``model`` attribute) adds: LOOP's classes ``0..C-1``
    reach torchvision as ``1..C`` (0 is its background), and a label out of range is refused."""

    def test_labels_are_shifted_past_the_background(self, entry):
        model = self.build(entry, num_classes=2).train()
        seen = {}
        inner = model.model.forward

        def spy(images, targets=None):
            seen["labels"] = [t["labels"].tolist() for t in targets]
            return inner(images, targets)

        model.model.forward = spy
        images, targets = self.samples(2, num_classes=2, seed=4)
        model(images, targets)
        assert seen["labels"] == [[v + 1 for v in t["labels"].tolist()] for t in targets]
        with pytest.raises(ValueError, match="0..1"):
            model(images, [{"boxes": t["boxes"], "labels": t["labels"] + 2} for t in targets])


def entry_fixture(module: str, name: str):
    """A module-scoped pytest fixture ``entry``: plugin ``name``'s registry entry from
    ``module``'s hook alone, for a plugin's tests outside :class:`DetectorPluginTests`
    (``entry = entry_fixture("loop_mydet.plugin", "mydet")`` at a test module's top)."""
    @pytest.fixture(scope="module")
    def entry():
        return registry_entry(importlib.import_module(module), name)
    return entry


@pytest.fixture(autouse=True)
def one_thread():
    """Torch on one thread for each test (``from loop_core.kit.plugin_tests import
    one_thread`` in a test module makes it autouse there): small models, steady timings."""
    with torch_threads(1):
        yield
