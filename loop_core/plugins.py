"""The plugin manager factory: loads every ``loop.plugins`` entry point, once per process."""

from __future__ import annotations

import functools

import pluggy

from loop_core import hookspecs
from loop_core.registry import Registry


def make_plugin_manager(load_entry_points: bool = True) -> pluggy.PluginManager:
    """A plugin manager with LOOP's hook specifications and the installed plugins loaded.

    :param load_entry_points: load the distributions that declare the entry-point group
        ``loop.plugins`` (turn off in tests that register plugins by hand).
    """
    pm = pluggy.PluginManager(hookspecs.PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    if load_entry_points:
        pm.load_setuptools_entrypoints(hookspecs.ENTRY_POINT_GROUP)
    pm.check_pending()
    return pm


def build_registry(pm: pluggy.PluginManager, store_configs: bool = True) -> Registry:
    """Run the registration hook of every plugin of ``pm`` into a new :class:`Registry`."""
    registry = Registry(store_configs=store_configs)
    pm.hook.loop_register_plugins(registry=registry)
    return registry


@functools.lru_cache(maxsize=1)
def default_registry() -> Registry:
    """The registry of the installed plugins (built once per process; Hydra's ConfigStore filled)."""
    return build_registry(make_plugin_manager())


def dataset_formats(pm: pluggy.PluginManager | None = None) -> dict:
    """All dataset formats: the core ones plus those contributed by ``loop_dataset_formats``."""
    from loop_core.data.formats import CORE_FORMATS

    formats = dict(CORE_FORMATS)
    for contributed in (pm or make_plugin_manager()).hook.loop_dataset_formats():
        for name, fmt in (contributed or {}).items():
            if name in formats:
                raise ValueError(f"dataset format {name!r} is defined twice")
            formats[name] = fmt
    return formats
