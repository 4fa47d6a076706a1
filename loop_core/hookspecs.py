"""The hook specifications of LOOP: everything a plugin can contribute.

A LOOP plugin is any Python distribution that declares an entry point in the group
``loop.plugins`` pointing at a module (or object) with functions marked ``@hookimpl``::

    # pyproject.toml of your package
    [project.entry-points."loop.plugins"]
    mydet = "my_package.plugin"

    # my_package/plugin.py
    from loop_core.hookspecs import hookimpl

    @hookimpl
    def loop_register_plugins(registry):
        registry.add("mydet", build_mydet, {"lr": 1e-3}, kind="detector")

The bundled detectors (``plugins/yolov3``, ``plugins/ssd``, ``plugins/fasterrcnn``) and baselines
(``baselines/sift``, ``baselines/bold``) are registered exactly this way, and so is the core's
own part (its dataset formats and configs: ``loop_core.builtin``, registered first, before the
entry points; see ``loop_core.plugins``). Every hook carries the project prefix ``loop_``.

What a detector, a baseline and a dataset format must provide, and the defaults of what they may
leave out, are the typed contracts of ``loop_core.contracts`` (``Detector``, ``Baseline``,
``DatasetFormat``); the helpers a plugin author needs (test helpers, torchvision adapters,
backbone weights, the dataset reader kit) are ``loop_core.kit``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pluggy

from loop_core.contracts import Baseline, DatasetFormat, Detector

if TYPE_CHECKING:  # pragma: no cover - typing only
    from loop_core.registry import Registry

PROJECT_NAME = "loop"
ENTRY_POINT_GROUP = "loop.plugins"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def loop_register_plugins(registry: "Registry") -> None:
    """Register the detectors and baselines that this plugin provides.

    Called once per process, when the plugin manager is created, before any configuration is
    composed. Call ``registry.add(name, factory, config, kind=...)`` once per model:

    :param registry: the :class:`loop_core.registry.Registry` to fill.

    ``kind="detector"``: ``factory(num_classes: int, cfg) -> Detector`` returns an
    *axis-aligned* detector (:class:`loop_core.contracts.Detector`: torchvision's detection
    contract; in training mode ``model(images, targets)`` returns a dict of scalar losses; in eval
    mode ``model(images)`` returns per image ``{"boxes": (N,4) xyxy, "labels": (N,) int64,
    "scores": (N,)}``). Labels are LOOP's expanded classes ``0..num_classes-1`` (no background
    index is reserved for you). Optional: ``backbone_parameters()`` with
    ``backbone_is_pretrained = True`` (the backbone is frozen during the first epochs only when
    both are there; default: not pretrained, never frozen) and ``prepare(boxes_wh)``. The LOOP
    wrapper turns it oriented; the detector never sees an angle.

    ``kind="baseline"``: ``factory(num_classes: int, cfg) -> Baseline``
    (:class:`loop_core.contracts.Baseline`): ``fit(dataset, cfg)`` (build its models from
    labelled frames) and ``predict(images)`` returning per image ``{"obb": (N,5), "cls": (N,),
    "score": (N,)}`` in LOOP's OBB convention; optional ``save(path)``/``load(path)`` (a cache
    of the fitted models; default: fitted every time).

    ``config`` (a dict or dataclass instance) is stored in Hydra's ConfigStore as the option
    ``detector=<name>``; it is passed back to the factory as ``cfg`` (with any user overrides).
    One key is special: a detector option ``class_groups`` whose value is ``"loop"`` reaches the
    factory as LOOP's structure of the expanded classes, ``[base_class, bin]`` (two lists of
    ``num_classes`` ints: the part and the angle bin of each label), for a detector that wants
    to share what it learns across the bins of a part or the parts of a bin
    (``loop_core.model_io.resolve_class_groups``; ``loop_yolov3`` uses it).
    """


@hookspec
def loop_dataset_formats() -> "dict[str, DatasetFormat] | None":
    """Contribute readers/writers of dataset formats, e.g. a labelling tool's export.

    The core's own formats (native, loop_original, dota, yolo_obb, cvat) come through this hook
    too, from the internal plugin ``loop_core.builtin``. A name defined twice is an error.

    :return: a mapping ``{format_name: format_object}``; each object follows
        :class:`loop_core.contracts.DatasetFormat`: ``name``, ``read(path, classes=None) ->
        loop_core.data.Dataset`` (``classes``: a class table to read against, see
        ``loop_core.data.formats``) and ``write(dataset, path) -> None``; optional
        ``description`` and ``sniff(path) -> bool`` (so that ``loop label first=PATH`` tells the
        format from the path; a plugin's formats are asked before the core's). Return ``None``
        to contribute nothing. Bad input should raise ``loop_core.data.FormatError`` (file,
        line, problem, fix); ``loop_core.kit.formats`` is the reader kit the core's formats use.
    """


@hookspec
def loop_config_dirs() -> "list[str | Path] | None":
    """Contribute folders of Hydra configs: the plugin's presets (``detector/<preset>.yaml``),
    and any other option of a config group (``dataset/``, ``train/``, ``experiment/`` ...).

    Each folder is added to Hydra's search path of every ``loop`` command, after the core's
    (``pkg://loop_core.conf``, contributed by ``loop_core.builtin`` through this same hook) and
    after the user's own folders (``--config-dir``, ``$LOOP_CONF``, ``hydra.searchpath=``), which
    override it. A preset typically extends the plugin's registered config::

        # my_package/conf/detector/mydet_small.yaml
        defaults:
          - mydet
          - _self_
        lr: 1e-4

    A preset or group option whose name another plugin (or the core) already ships is a
    :class:`loop_core.registry.RegistryError` naming both; ``loop plugins`` lists the presets.

    :return: a list of ``"pkg://my_package.conf"`` entries (the package must be importable and
        ship the yaml files as package data) or folders (``str`` / ``Path``); ``None`` for none.
    """
