"""Where LOOP's configs come from: Hydra's search path, built the same way for every command.

LOOP's own configs are package data (``loop_core/conf/``, Hydra's ``pkg://loop_core.conf``), so
an installed wheel works from any folder. Every plugin adds its own config folder (its presets:
``detector/<preset>.yaml``) through the hook ``loop_config_dirs``, and the core adds its folder
through that hook too, as an internal plugin registered first (``loop_core.builtin``).

The search path, highest priority first (``loop <cmd> --info searchpath`` prints it; a Hydra
search-path plugin registered by :func:`activate` puts it in place around Hydra's ``main``
entry, the core's folder):

1. ``--config-dir DIR`` (Hydra's own flag, one folder);
2. the folders of ``$LOOP_CONF`` (``os.pathsep``-separated) and of a ``hydra.searchpath=[...]``
   override given on the command line, in that order;
3. in a source checkout, the checkout's ``conf/`` folder beside ``loop_core/`` when it exists
   (the project's own overrides; the core's configs themselves live in ``loop_core/conf``);
4. the core's ``pkg://loop_core.conf``;
5. the plugins' folders, in the order of registration (a name defined twice among 4 and 5 is a
   :class:`~loop_core.registry.RegistryError` when the registry is built).

A file of the same group and name found earlier wins, so a user folder overrides any shipped
preset; a new file simply adds an option.

The modules above this one reach Hydra and OmegaConf through it only: composition
(:func:`compose`, :func:`load_option`), the ``loop`` command's Hydra app (:func:`run_main`,
:func:`hydra_flags`, :func:`override_keys`) and what a running one chose (:func:`run_choice`,
:func:`run_overrides`, :func:`multirun_job`), and config nodes (:func:`to_container`,
:func:`to_node`, :func:`unlocked`, :func:`is_dict_node`, :func:`is_list_node`,
:func:`raw_value`). The layers below it (the registry's ConfigStore, the structured-config
checks) have :mod:`loop_core.schema`; the two are LOOP's config layer, the only modules that
import Hydra and OmegaConf (docs/architecture.md, "Layers").
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from loop_core.errors import ConfigError
from loop_core.paths import as_entry, resolve_dir
from loop_core.schema import to_container  # noqa: F401  (a node as plain dicts and lists)

#: The core's configs (Hydra's package search path).
CORE_CONF = "pkg://loop_core.conf"
SEARCHPATH_KEY = "hydra.searchpath"


def source_checkout_conf() -> Path | None:
    """The checkout's ``conf/`` folder beside ``loop_core/``, when loop_core runs from a source
    checkout (its parent holds loop-core's ``pyproject.toml``) and that folder exists."""
    root = Path(__file__).resolve().parents[1]
    project = root / "pyproject.toml"
    if not project.is_file() or not (root / "conf").is_dir():
        return None
    try:
        if 'name = "loop-core"' not in project.read_text(encoding="utf-8"):
            return None
    except OSError:  # pragma: no cover - unreadable
        return None
    return root / "conf"


def env_dirs() -> list[str]:
    """The folders of ``$LOOP_CONF`` (``os.pathsep``-separated), as ``file://`` entries."""
    raw = os.environ.get("LOOP_CONF", "")
    out = []
    for part in raw.split(os.pathsep):
        if not part.strip():
            continue
        path = Path(part).expanduser().resolve()
        if not path.is_dir():
            raise ConfigError(f"LOOP_CONF names {path}, which is not a folder (fix: create it or "
                              f"drop it from LOOP_CONF)")
        out.append(f"file://{path}")
    return out


def plugin_dirs() -> list[str]:
    """The config folders of the core and the installed plugins (hook ``loop_config_dirs``)."""
    from loop_core.plugins import default_registry

    return list(default_registry().config_dirs())


def search_path(user: Sequence[str] = ()) -> list[str]:
    """LOOP's config folders, highest priority first: the user's (``$LOOP_CONF``, then
    ``user``), the checkout's ``conf/``, the core's and the plugins' folders (``--config-dir``,
    which Hydra puts first, aside)."""
    entries = [*env_dirs(), *(as_entry(u) for u in user)]
    checkout = source_checkout_conf()
    if checkout is not None:
        entries.append(as_entry(checkout))
    entries += plugin_dirs()
    seen, out = set(), []
    for e in entries:
        if e not in seen:
            seen.add(e)
            out.append(e)
    return out


def split_searchpath_override(overrides: Iterable[str]) -> tuple[list[str], list[str]]:
    """``(user search-path entries, the other overrides)``: a ``hydra.searchpath=[a,b]`` given on
    the command line is merged into LOOP's search path instead of replacing it."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    user, rest = [], []
    for arg in overrides:
        key = arg.split("=", 1)[0].lstrip("+~")
        if key == SEARCHPATH_KEY:
            value = OverridesParser.create().parse_override(arg).value()
            user += [str(v) for v in (value if isinstance(value, list) else [value])]
        else:
            rest.append(arg)
    return user, rest


class _State:
    user: tuple[str, ...] = ()   # the current command's user folders (--config-dir aside)
    active = False


def set_user_dirs(user: Sequence[str] = ()) -> None:
    """The user's folders (``hydra.searchpath=[...]`` of the command line) for the next compose."""
    _State.user = tuple(as_entry(u) for u in user)


def is_loop_main(path: str) -> bool:
    """Whether a Hydra search-path entry is the core's config folder (``pkg://loop_core.conf``,
    or that folder as ``file://``): the search path of a LOOP app."""
    from loop_core.paths import CORE_CONF_DIR

    if path.rstrip("/") == CORE_CONF:
        return True
    if "://" in path and not path.startswith("file://"):
        return False
    local = path[len("file://"):] if path.startswith("file://") else path
    try:
        return Path(local).resolve() == CORE_CONF_DIR
    except OSError:  # pragma: no cover
        return False


def _manipulate(search_path) -> None:
    """Put LOOP's folders around the core's (Hydra's ``main``): the user's and the checkout's
    ``conf/`` before it, the plugins' after it."""
    from hydra.core.config_search_path import SearchPathQuery

    main = [e for e in search_path.get_path() if e.provider == "main"]
    if not main or not is_loop_main(main[0].path):
        return  # another Hydra app in this process: not ours to touch
    before = [*env_dirs(), *_State.user]
    checkout = source_checkout_conf()
    if checkout is not None:
        before.append(as_entry(checkout))
    core = main[0].path
    for entry in before:
        search_path.prepend("loop-user", entry, anchor=SearchPathQuery(provider="main"))
    last = SearchPathQuery(provider="main")
    for entry in plugin_dirs():
        if entry.rstrip("/") == CORE_CONF or entry == core:
            continue
        search_path.append("loop-plugin", entry, anchor=last)
        last = SearchPathQuery(provider="loop-plugin", path=entry)


def activate() -> None:
    """Register LOOP's search-path plugin with Hydra (once per process): every Hydra app whose
    primary folder is the core's (``loop``, ``initialize_config_module("loop_core.conf")``,
    ``initialize_config_dir(loop_core.paths.conf_dir())``) then sees the user's, the checkout's
    and the plugins' folders as :func:`search_path` lists them."""
    if _State.active:
        return
    from hydra.core.plugins import Plugins
    from hydra.plugins.search_path_plugin import SearchPathPlugin

    class LoopSearchPath(SearchPathPlugin):
        def manipulate_search_path(self, search_path) -> None:
            _manipulate(search_path)

    Plugins.instance().register(LoopSearchPath)
    _State.active = True


def config_dirs(user: Sequence[str] = ()) -> list[Path]:
    """The existing local folders of :func:`search_path`, highest priority first."""
    out = []
    for entry in search_path(user):
        path = resolve_dir(entry)
        if path is not None and path.is_dir():
            out.append(path)
    return out


def find(relative: str, user: Sequence[str] = ()) -> Path:
    """The first file ``relative`` (e.g. ``train.yaml``, ``dataset/demo.yaml``) on the search path.

    :raises ConfigError: when no folder has it (the error lists the folders searched).
    """
    dirs = config_dirs(user)
    for d in dirs:
        if (d / relative).is_file():
            return d / relative
    raise ConfigError(f"no config {relative} in LOOP's config folders "
                      f"({', '.join(map(str, dirs))})")


def group_options(group: str, user: Sequence[str] = ()) -> list[str]:
    """The yaml options of a config group across the search path (ConfigStore nodes aside)."""
    names = set()
    for d in config_dirs(user):
        names |= {p.stem for p in (d / group).glob("*.yaml")}
    return sorted(names)


def groups(user: Sequence[str] = ()) -> set[str]:
    """The config groups that have a folder somewhere on the search path."""
    out = set()
    for d in config_dirs(user):
        out |= {p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith("_")}
    return out


def compose(config_name: str = "config", overrides: Sequence[str] = (),
            return_hydra_config: bool = False):
    """Compose a LOOP config as ``loop <config_name> overrides...`` would, without running it
    (tests, benchmarks, ``loop compare``'s per-detector configs). The installed plugins are
    loaded first (their configs and presets). Inside a running Hydra app (a ``loop`` command)
    it composes with that app's Hydra; elsewhere it initialises one for the call."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from loop_core.plugins import default_registry

    default_registry()  # plugins' config nodes into Hydra's ConfigStore; the search path
    activate()
    user, rest = split_searchpath_override(overrides)
    if GlobalHydra.instance().is_initialized():
        return hydra_compose(config_name=config_name, overrides=rest,
                             return_hydra_config=return_hydra_config)
    set_user_dirs(user)
    try:
        with initialize_config_module("loop_core.conf", version_base="1.3"):
            return hydra_compose(config_name=config_name, overrides=rest,
                                 return_hydra_config=return_hydra_config)
    finally:
        set_user_dirs(())


def load_option(group: str, name: str):
    """The node of ``<group>/<name>.yaml`` (the first on the search path) with the options of its
    ``defaults`` list, of the same group, merged first, as Hydra does; no interpolation
    resolved (``load_option("dataset", "demo").synth``)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(find(f"{group}/{name}.yaml"))
    base = OmegaConf.create()
    for d in cfg.get("defaults", []) or []:
        if isinstance(d, str) and d != "_self_":
            base = OmegaConf.merge(base, load_option(group, d))
    return OmegaConf.merge(base, {k: v for k, v in cfg.items() if k != "defaults"})


# -- the loop command's Hydra app ----------------------------------------------------------------

def run_main(config_name: str, task: Callable[[Any], Any]) -> None:
    """Run ``task(cfg)`` as Hydra's app (``hydra.main``) of the core's ``<config_name>.yaml``, on
    the command line of ``sys.argv``: once, or once a job of a multirun (``-m``).

    :raises SystemExit: Hydra's, on a composition error (after printing it) and after ``--help``
        or ``--cfg``.
    """
    import hydra

    hydra.main(version_base="1.3", config_path=CORE_CONF, config_name=config_name)(task)()


def hydra_flags() -> dict[str, tuple]:
    """Hydra's command-line flags (``-m``, ``--cfg``, ``--config-dir``, ...): option string ->
    ``(nargs, choices)`` of its argparse action."""
    from hydra._internal.utils import get_args_parser

    takes: dict[str, tuple] = {}
    for action in get_args_parser()._actions:
        for option in action.option_strings:
            takes[option] = (action.nargs, action.choices)
    return takes


def override_keys(overrides: Sequence[str]) -> list[tuple[str, bool]]:
    """``(key or group, whether it sweeps)`` of each override, as Hydra parses it (``a=1,2``
    sweeps ``a``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(list(overrides))
    return [(o.key_or_group, o.is_sweep_override()) for o in parsed]


def run_choice(group: str) -> str | None:
    """The option the running Hydra app picked for a config group (``detector=yolov3_tiny`` ->
    ``"yolov3_tiny"``); ``None`` outside one (a config made with :func:`compose`)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return HydraConfig.get().runtime.choices.get(group)
    except (ValueError, ImportError):  # "HydraConfig was not set"
        return None


def run_overrides() -> list[str]:
    """The command line's overrides of the running Hydra app (its task overrides); none outside
    one."""
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


def multirun_job() -> tuple[str, int] | None:
    """``(override_dirname, job number)`` of the running Hydra job when it is a job of a multirun
    (``-m``); ``None`` otherwise."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized() or HydraConfig.get().mode != RunMode.MULTIRUN:
        return None
    job = HydraConfig.get().job
    return job.override_dirname, job.num


# -- config nodes ----------------------------------------------------------------------------------

def to_node(data):
    """Plain dicts and lists (or a node) as an OmegaConf node, read as a composed config is
    (``cfg.key``, ``cfg.get(key)``)."""
    from omegaconf import OmegaConf

    return OmegaConf.create(data)


@contextmanager
def unlocked(cfg) -> Iterator[Any]:
    """``cfg`` (a composed config, struct mode on) open to new and deleted keys inside the
    block (``open_dict``)."""
    from omegaconf import open_dict

    with open_dict(cfg):
        yield cfg


def is_dict_node(value) -> bool:
    """Whether ``value`` is a mapping node of a config (``DictConfig``)."""
    from omegaconf import DictConfig

    return isinstance(value, DictConfig)


def is_list_node(value) -> bool:
    """Whether ``value`` is a list node of a config (``ListConfig``)."""
    from omegaconf import ListConfig

    return isinstance(value, ListConfig)


def raw_value(node, key):
    """``node[key]`` as written, its interpolation not resolved (``${oc.env:HOME}``): for a value
    that resolves only in a running app."""
    return node._get_node(key)._value()
