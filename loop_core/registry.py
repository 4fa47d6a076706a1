"""The registry of detectors and baselines, filled by plugins through ``loop_register_plugins``."""

from __future__ import annotations

import dataclasses
import importlib.metadata as metadata
from dataclasses import dataclass
from typing import Any, Callable

from loop_core.errors import UserError

KINDS = ("detector", "baseline")
CONFIG_GROUP = "detector"

HOW_TO_INSTALL = (
    "A LOOP plugin is a Python distribution that declares an entry point in the group "
    "'loop.plugins'; install it into this environment (e.g. `.venv/bin/pip install -e "
    "path/to/plugin`) and check it with `loop plugins`. See README, 'Write your own detector "
    "plugin'."
)


class RegistryError(UserError, LookupError):
    """A plugin name that is unknown or registered twice (a user error: one line, exit 2)."""


@dataclass(frozen=True)
class PluginEntry:
    """One registered detector or baseline (what ``loop plugins`` prints)."""

    name: str
    kind: str
    factory: Callable[..., Any]
    config: dict
    module: str
    distribution: str
    version: str


def _distribution_of(module: str) -> tuple[str, str]:
    """``(distribution, version)`` that ships the top-level package of ``module``."""
    top = module.split(".")[0]
    dists = metadata.packages_distributions().get(top, [])
    if not dists:
        return "(not installed)", "-"
    name = dists[0]
    try:
        return name, metadata.version(name)
    except metadata.PackageNotFoundError:  # pragma: no cover - broken metadata
        return name, "-"


def config_dict(config: Any, resolve: bool = False) -> dict:
    """A config (dict, dataclass instance, OmegaConf node or ``None``) as a plain dict."""
    if config is None:
        return {}
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    if isinstance(config, dict):
        return dict(config)
    try:  # an OmegaConf node
        from omegaconf import OmegaConf

        return OmegaConf.to_container(config, resolve=resolve)  # type: ignore[return-value]
    except Exception as exc:  # pragma: no cover - defensive
        raise TypeError(f"plugin config must be a dict or dataclass, got {type(config)}") from exc


class Registry:
    """Name -> :class:`PluginEntry`; also stores each config in Hydra's ConfigStore.

    :param store_configs: put each plugin's config node in Hydra's ConfigStore under the group
        ``detector`` (so that ``detector=<name>`` works as an override).
    """

    def __init__(self, store_configs: bool = True):
        self._entries: dict[str, PluginEntry] = {}
        self._store_configs = store_configs

    def add(self, name: str, factory: Callable[..., Any], config: Any = None,
            kind: str = "detector") -> PluginEntry:
        """Register ``factory`` under ``name`` (see ``loop_core.hookspecs.loop_register_plugins``)."""
        if kind not in KINDS:
            raise ValueError(f"plugin {name!r}: kind must be one of {KINDS}, got {kind!r}")
        module = getattr(factory, "__module__", None) or "?"
        dist, version = _distribution_of(module)
        if name in self._entries:
            old = self._entries[name]
            raise RegistryError(
                f"duplicate plugin name {name!r}: registered by {old.distribution} "
                f"({old.module}) and again by {dist} ({module}). Uninstall one of the two "
                f"distributions, or rename one of the plugins."
            )
        node = {**config_dict(config), "name": name, "kind": kind}
        entry = PluginEntry(name, kind, factory, node, module, dist, version)
        self._entries[name] = entry
        if self._store_configs:
            from hydra.core.config_store import ConfigStore

            ConfigStore.instance().store(group=CONFIG_GROUP, name=name, node=node,
                                         provider=dist)
        return entry

    def get(self, name: str) -> PluginEntry:
        """The entry called ``name``; an unknown name lists the available ones and how to install."""
        try:
            return self._entries[name]
        except KeyError:
            available = ", ".join(sorted(self._entries)) or "(none installed)"
            raise RegistryError(
                f"unknown detector {name!r}. Available detectors: {available}. {HOW_TO_INSTALL}"
            ) from None

    def names(self, kind: str | None = None) -> list[str]:
        return sorted(n for n, e in self._entries.items() if kind is None or e.kind == kind)

    def entries(self) -> list[PluginEntry]:
        return [self._entries[n] for n in sorted(self._entries)]

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def __len__(self) -> int:
        return len(self._entries)


def plugin_options(cfg, defaults: dict, plugin: str) -> dict:
    """A plugin's options: ``{**defaults, **cfg}`` as a plain dict.

    ``cfg`` is what the factory receives (a dict or an OmegaConf node, with the registry's
    ``name``/``kind`` keys, which are dropped); a key that ``defaults`` does not know is an error
    listing the valid ones, so a misspelt override never passes silently.
    """
    opts = {k: v for k, v in config_dict(cfg, resolve=True).items() if k not in ("name", "kind")}
    unknown = sorted(set(opts) - set(defaults))
    if unknown:
        raise ValueError(f"unknown detector option(s) {unknown} for {plugin}; valid: "
                         f"{', '.join(defaults)}")
    return {**defaults, **opts}
