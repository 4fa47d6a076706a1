"""The registry of what plugins contribute: detectors and baselines (``loop_register_plugins``),
config folders and their presets (``loop_config_dirs``). The core's own config folder is
registered the same way, first (``loop_core.builtin``)."""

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
    "path/to/plugin`) and check it with `loop plugins`. See docs/plugins.md, 'Write a detector "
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


def distribution_of(module: str) -> tuple[str, str]:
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
        from loop_core.schema import to_container

        return to_container(config, resolve=resolve)  # type: ignore[return-value]
    except Exception as exc:  # pragma: no cover - defensive
        raise TypeError(f"plugin config must be a dict or dataclass, got {type(config)}") from exc


@dataclass(frozen=True)
class PresetEntry:
    """One option of a config group shipped in a plugin's (or the core's) config folder, e.g. the
    detector preset ``yolov3_tiny`` of ``loop-yolov3`` (``detector/yolov3_tiny.yaml``)."""

    name: str
    group: str
    extends: str | None        # the first entry of its defaults list (a preset's plugin)
    path: str                  # the yaml file
    config_dir: str            # the search-path entry it came from (pkg://... or file://...)
    module: str
    distribution: str
    version: str


def _extends(path) -> str | None:
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError):
        return None
    for item in (data.get("defaults") or []) if isinstance(data, dict) else []:
        if isinstance(item, str) and item != "_self_":
            return item
    return None


class Registry:
    """Name -> :class:`PluginEntry`; also stores each config in Hydra's ConfigStore.

    :param store_configs: put each plugin's config node in Hydra's ConfigStore under the group
        ``detector`` (so that ``detector=<name>`` works as an override).
    """

    def __init__(self, store_configs: bool = True):
        self._entries: dict[str, PluginEntry] = {}
        self._store_configs = store_configs
        self._config_dirs: list[str] = []
        self._presets: dict[tuple[str, str], PresetEntry] = {}

    def add(self, name: str, factory: Callable[..., Any], config: Any = None,
            kind: str = "detector") -> PluginEntry:
        """Register ``factory`` under ``name`` (see ``loop_core.hookspecs.loop_register_plugins``)."""
        if kind not in KINDS:
            raise ValueError(f"plugin {name!r}: kind must be one of {KINDS}, got {kind!r}")
        module = getattr(factory, "__module__", None) or "?"
        dist, version = distribution_of(module)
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
            from loop_core.schema import store_node

            store_node(CONFIG_GROUP, name, node, provider=dist)
        return entry

    def add_config_dir(self, path, module: str = "?") -> list[PresetEntry]:
        """Take a plugin's config folder (``pkg://package.conf`` or a folder): it joins Hydra's
        search path of every ``loop`` command, and each of its yaml files (``<group>/<name>.yaml``)
        becomes a preset of that group.

        :raises RegistryError: a preset whose group and name another folder already ships, or a
            detector preset named like a registered plugin (naming both and the fix).
        """
        from loop_core.paths import as_entry, resolve_dir

        entry = as_entry(path)
        folder = resolve_dir(entry)
        if folder is None or not folder.is_dir():
            raise RegistryError(f"config folder {entry} (from {module}) does not exist; a plugin's "
                                f"loop_config_dirs must return folders that ship with it (package "
                                f"data: pkg://<package>.conf)")
        if entry in self._config_dirs:
            return []
        dist, version = distribution_of(module)
        added = []
        for group_dir in sorted(p for p in folder.iterdir() if p.is_dir()
                                and not p.name.startswith(("_", "."))):
            for file in sorted(group_dir.glob("*.yaml")):
                key = (group_dir.name, file.stem)
                if key in self._presets:
                    old = self._presets[key]
                    raise RegistryError(
                        f"duplicate preset {key[0]}={key[1]}: shipped by {old.distribution} "
                        f"({old.path}) and again by {dist} ({file}). Uninstall one of the two "
                        f"distributions, or rename one of the presets.")
                if key[0] == CONFIG_GROUP and key[1] in self._entries:
                    raise RegistryError(
                        f"detector preset {key[1]!r} ({file}, {dist}) has the name of the "
                        f"registered plugin {key[1]!r} ({self._entries[key[1]].distribution}); "
                        f"rename the preset")
                preset = PresetEntry(key[1], key[0], _extends(file), str(file), entry, module,
                                     dist, version)
                self._presets[key] = preset
                added.append(preset)
        self._config_dirs.append(entry)
        return added

    def config_dirs(self) -> list[str]:
        """The search-path entries of the registered config folders, in registration order
        (the core's first)."""
        return list(self._config_dirs)

    def presets(self, group: str | None = CONFIG_GROUP) -> list[PresetEntry]:
        """The presets of ``group`` (all groups for ``None``), sorted by group and name."""
        return [p for k, p in sorted(self._presets.items()) if group is None or k[0] == group]

    def preset_names(self, group: str = CONFIG_GROUP) -> list[str]:
        return [p.name for p in self.presets(group)]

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
    ``name``/``kind`` keys, which are dropped); checked against a structured-config schema made
    from ``defaults`` (``loop_core.schema``): a key that ``defaults`` does not know is an error
    listing the valid ones, and a value of another type than its default's is an error naming
    it, so a misspelt or mistyped override never passes silently.
    """
    from loop_core.schema import check, schema_from_defaults

    opts = {k: v for k, v in config_dict(cfg, resolve=True).items() if k not in ("name", "kind")}
    schema = schema_from_defaults(f"{plugin}_options", defaults)
    opts = check(schema, opts, f"detector ({plugin})", PluginOptionError,
                 unknown=lambda bad, valid, where: (f"unknown detector option(s) {bad} for "
                                                    f"{plugin}; valid: {', '.join(valid)}"))
    return {**defaults, **opts}


class PluginOptionError(UserError, ValueError):
    """A plugin option the plugin does not have, or of the wrong type (one line, exit 2)."""
