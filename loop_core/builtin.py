"""The core's own contributions, registered as an internal plugin (first, before entry points).

The core takes the path a third-party plugin takes: its dataset formats come through the hook
``loop_dataset_formats`` and its configs (``pkg://loop_core.conf``) through ``loop_config_dirs``,
exactly as ``loop_yolov3`` ships its presets. ``loop_core.plugins.make_plugin_manager`` registers
this module before it loads the ``loop.plugins`` entry points (tox's internal plugins).
"""

from __future__ import annotations

from loop_core.hookspecs import hookimpl

#: The core's config folder (package data), at the head of the plugins' folders.
CORE_CONF = "pkg://loop_core.conf"


@hookimpl
def loop_config_dirs():
    return [CORE_CONF]


@hookimpl
def loop_dataset_formats():
    from loop_core.data.formats import CORE_FORMATS

    return dict(CORE_FORMATS)
