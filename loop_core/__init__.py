"""LOOP: 3-DoF poses (x, y, heading) of parts on a table from any 2D object detector.

In Python (:mod:`loop_core.api`)::

    model = loop_core.load("runs/mine/best.ckpt")   # or an exported model.onnx
    poses = model.predict("frame.jpg")              # or a BGR uint8 array (H, W, 3)
    best = loop_core.train("data/mine", "runs/mine", **{"train.epochs": 30})
    loop_core.label("videos/", "labels/", "data/mine")

Public API (docs/architecture.md): :func:`load` (a :class:`Model`, whose ``predict`` gives
:class:`Pose` s), :func:`train`, :func:`label`, and the modules ``loop_core.geometry``,
``loop_core.codec``, ``loop_core.evaluation``, ``loop_core.labeling``. The names are imported
on first use (PEP 562), so ``import loop_core`` imports no torch and has no side effects.

``loop_core.train`` is also the training module (``from loop_core import train`` gives it, as
before); the module is callable, ``loop_core.train(dataset_root, out, ...)`` being
:func:`loop_core.api.train`.
"""

import sys as _sys
import types as _types

__version__ = "0.1.0"

__all__ = ["Model", "Pose", "__version__", "label", "load", "train"]

_FROM_API = ("Model", "Pose", "label", "load")


class _TrainModule(_types.ModuleType):
    """The training module ``loop_core.train``, callable as :func:`loop_core.api.train`."""

    def __call__(self, dataset_root, out, detector="yolov3_tiny", overrides=None, **options):
        from loop_core.api import train

        return train(dataset_root, out, detector, overrides, **options)


class _Package(_types.ModuleType):
    # The import system binds a submodule on its package with setattr: the training module
    # becomes callable however it is first imported (`import loop_core.train`, or here).
    def __setattr__(self, name, value):
        if name == "train" and type(value) is _types.ModuleType:
            value.__class__ = _TrainModule
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package


def __getattr__(name):
    if name in _FROM_API:
        from loop_core import api

        return getattr(api, name)
    if name == "train":
        import importlib

        return importlib.import_module("loop_core.train")
    raise AttributeError(f"module 'loop_core' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
