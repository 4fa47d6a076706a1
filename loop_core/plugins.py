"""The plugin manager: the core's internal plugin first, then every ``loop.plugins`` entry point.

As in tox (``tox/plugin/manager.py``), the core's own part (``loop_core.builtin``: its dataset
formats and its config folder) is registered on the same manager, through the same hooks, before
the entry points are loaded; nothing of the core is looked up outside the manager.
"""

from __future__ import annotations

import functools
import importlib

import pluggy

from loop_core import hookspecs
from loop_core.registry import Registry, distribution_of

#: Modules of the core registered as plugins before the entry points, in this order.
INTERNAL_PLUGINS = ("loop_core.builtin",)


def make_plugin_manager(load_entry_points: bool = True) -> pluggy.PluginManager:
    """A plugin manager with LOOP's hook specifications, the core's internal plugins and (unless
    turned off) the installed plugins loaded.

    :param load_entry_points: load the distributions that declare the entry-point group
        ``loop.plugins`` (turn off in tests that register plugins by hand; the internal plugins
        are registered either way).
    """
    pm = pluggy.PluginManager(hookspecs.PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    for name in INTERNAL_PLUGINS:
        pm.register(importlib.import_module(name), name=name)
    if load_entry_points:
        pm.load_setuptools_entrypoints(hookspecs.ENTRY_POINT_GROUP)
    pm.check_pending()
    return pm


def _impls(hook) -> list:
    """A hook's implementations in the order of registration (internal plugins first)."""
    return list(hook.get_hookimpls())


def build_registry(pm: pluggy.PluginManager, store_configs: bool = True) -> Registry:
    """Run the registration hooks of every plugin of ``pm`` into a new :class:`Registry`: the
    detectors and baselines (``loop_register_plugins``), then the config folders and their
    presets (``loop_config_dirs``), plugin by plugin in the order of registration."""
    registry = Registry(store_configs=store_configs)
    pm.hook.loop_register_plugins(registry=registry)
    for impl in _impls(pm.hook.loop_config_dirs):
        module = getattr(impl.function, "__module__", None) or "?"
        for entry in impl.function() or []:
            registry.add_config_dir(entry, module=module)
    return registry


@functools.lru_cache(maxsize=1)
def default_plugin_manager() -> pluggy.PluginManager:
    """The plugin manager of the installed plugins (made once per process)."""
    return make_plugin_manager()


@functools.lru_cache(maxsize=1)
def default_registry() -> Registry:
    """The registry of the installed plugins (built once per process; Hydra's ConfigStore
    filled). A Hydra app of one's own also needs LOOP's search path registered with Hydra:
    :func:`loop_core.config.activate` (which :func:`loop_core.config.compose` and the ``loop``
    command call)."""
    return build_registry(default_plugin_manager())


def dataset_formats(pm: pluggy.PluginManager | None = None) -> dict:
    """Every dataset format contributed through ``loop_dataset_formats``: the core's (its
    internal plugin, registered first) and the plugins', in the order of registration.

    :raises ValueError: a format name defined twice (naming both modules).
    """
    formats: dict = {}
    origin: dict = {}
    for impl in _impls((pm or default_plugin_manager()).hook.loop_dataset_formats):
        module = getattr(impl.function, "__module__", None) or "?"
        for name, fmt in (impl.function() or {}).items():
            if name in formats:
                raise ValueError(f"dataset format {name!r} is defined twice: by {origin[name]} "
                                 f"and by {module}; uninstall or rename one")
            formats[name], origin[name] = fmt, module
    return formats


__all__ = ["INTERNAL_PLUGINS", "build_registry", "dataset_formats", "default_plugin_manager",
           "default_registry", "distribution_of", "make_plugin_manager"]
