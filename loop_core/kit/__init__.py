"""The kit for LOOP plugin authors: public, documented, used by the bundled plugins themselves.

* :mod:`loop_core.kit.formats`: the dataset reader/writer kit of the core's formats (class
  tables, the LOOP sidecar, located errors, path checks, safe writes) and :class:`Format`, a
  ready :class:`~loop_core.contracts.DatasetFormat` for the hook ``loop_dataset_formats``;
* :mod:`loop_core.kit.testing`: test helpers (a plugin's registry entry without the other
  installed plugins, tiny detection data, a toy dataset on disk, contract checks, one-thread
  torch);
* :mod:`loop_core.kit.plugin_tests`: the tests every bundled detector plugin passes, a class to
  subclass in a plugin's own tests (needs pytest);
* :mod:`loop_core.kit.torchvision`: adapters for plugins that wrap a torchvision detector (its
  background class 0 in and out; a box generator's fitted sizes as state saved with the weights);
* :mod:`loop_core.kit.backbone_weights`: loading a local ImageNet state dict into a backbone;
* :mod:`loop_core.kit.class_groups`: LOOP's (part, bin) class groupings as a head indexes them
  (``detector.class_groups: loop``);
* :mod:`loop_core.kit.notes`: the wording of a detector's ``training_note``.

The contracts themselves (``Detector``, ``Baseline``, ``DatasetFormat``) are
:mod:`loop_core.contracts`; the hooks are :mod:`loop_core.hookspecs`. Importing this package
imports none of its modules (``torch`` is needed only by ``testing``, ``torchvision``,
``backbone_weights`` and ``class_groups``).
"""

__all__ = ["backbone_weights", "class_groups", "formats", "notes", "testing", "torchvision"]
