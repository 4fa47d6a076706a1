"""Typed option checking through Hydra's structured configs (OmegaConf dataclass schemas), and
for the registry, which is below :mod:`loop_core.config`, an OmegaConf node as plain containers
(:func:`to_container`) and Hydra's ConfigStore (:func:`store_node`). With :mod:`loop_core.config`
it is the config layer, the only modules of LOOP that import Hydra and OmegaConf
(docs/architecture.md, "Layers").

Every options object of LOOP (the training schedule, the generator's recipe, the labeller's
options, a plugin's options, the baselines' pipeline) is checked the same way: its dataclass (or,
for a plugin's dict of defaults, a dataclass made from it) is an OmegaConf *structured* config,
the given options are merged into it, and OmegaConf refuses a key the schema does not have and a
value that does not fit the field's type. :func:`check` turns those refusals into one error that
names the option, the value and the valid keys; nothing is silently replaced.

The schemas are also stored in Hydra's ConfigStore under the group ``schema``
(``schema/train``, ``schema/synth``, ``schema/propagate``, ``schema/features``; a plugin's as
``schema/detector_<name>``), so that a config file can extend one (``defaults:
[/schema/train@_here_, _self_]``) and ``loop <cmd> --info`` lists them.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Callable, Iterable, Mapping

from loop_core.errors import ConfigError

SCHEMA_GROUP = "schema"
_SUPPORTED = (int, float, bool, str)


def _field_type(tp):
    """The annotation OmegaConf can check for ``tp`` (``Any`` for what it cannot)."""
    origin = typing.get_origin(tp)
    if tp in _SUPPORTED or tp is Any:
        return tp
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and args[0] in _SUPPORTED:
            return typing.Optional[args[0]]
        return Any
    if tp in (dict,) or origin is dict:
        return typing.Optional[typing.Dict[str, Any]]
    if tp in (list, tuple) or origin in (list, tuple):
        return Any  # lists and tuples are checked by their owners (tuples stay tuples)
    return Any  # nested dataclasses are checked by their owners with their own schema


def schema_of(name: str, *classes: type, skip: Iterable[str] = ()) -> type:
    """A dataclass with the fields of ``classes`` (later ones after earlier ones), each typed as
    OmegaConf can check it; fields in ``skip`` are left out."""
    skip = set(skip)
    fields = []
    for cls in classes:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name in skip:
                continue
            tp = _field_type(hints.get(f.name, Any))
            if tp in _SUPPORTED:  # None is for the owner's own range check to judge
                tp = typing.Optional[tp]
            fields.append((f.name, tp, dataclasses.field(default=None)))
    return dataclasses.make_dataclass(name, fields)


def schema_from_defaults(name: str, defaults: Mapping[str, Any]) -> type:
    """A dataclass whose fields are the keys of ``defaults``, typed by their default values
    (``None``, lists and dicts: any value; ``int`` defaults also take whole floats)."""
    fields = []
    for key, value in defaults.items():
        if isinstance(value, bool):
            tp = typing.Optional[bool]
        elif isinstance(value, float):
            tp = typing.Optional[float]
        elif isinstance(value, int):
            tp = typing.Optional[int]
        elif isinstance(value, str):
            tp = typing.Optional[str]
        else:
            tp = Any
        fields.append((str(key), tp, dataclasses.field(default=None)))
    return dataclasses.make_dataclass(name, fields)


def check(schema: type, data: Mapping[str, Any] | None, where: str,
          error: Callable[[str], Exception] = ConfigError,
          unknown: Callable[[list[str], list[str], str], str] | None = None) -> dict:
    """Merge ``data`` into the structured config ``schema``: a plain dict of the given keys.

    :param where: the options' name in messages (``train``, ``synth``, ``detector``).
    :param error: the exception type raised (one line: option, value, what was expected).
    :param unknown: ``unknown(keys, valid, path)`` -> the message for keys the schema lacks
        (default: ``unknown <where> option(s) [...]; valid: ...``).
    :raises error: an unknown key or a value of the wrong type.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import ConfigKeyError, ValidationError

    data = {} if data is None else dict(data)
    base = OmegaConf.structured(schema)
    valid = [f.name for f in dataclasses.fields(schema)]
    bad = sorted(set(data) - set(valid))
    if bad:
        message = (unknown(bad, valid, where) if unknown else
                   f"unknown {where} option(s) {bad}; valid: {', '.join(valid)}")
        raise error(message)
    try:
        merged = OmegaConf.merge(base, data)
    except ConfigKeyError as exc:  # pragma: no cover - caught above for the top level
        raise error(f"{where}: {exc.msg if hasattr(exc, 'msg') else exc}") from None
    except ValidationError as exc:
        key = str(getattr(exc, "full_key", "") or "?")
        value = data.get(key.split(".")[0], "?")
        want = str(getattr(exc, "msg", exc)).split("\n")[0]
        raise error(f"{where}.{key}={value!r}: {want}") from None
    return {k: _plain(merged, k) for k in data}


def _plain(node, key):
    from omegaconf import DictConfig, ListConfig

    value = node[key]
    if isinstance(value, (DictConfig, ListConfig)):
        return to_container(value)
    return value


def to_container(node, resolve: bool = True):
    """An OmegaConf node (a composed config or a part of it) as plain dicts and lists, its
    interpolations resolved unless ``resolve=False`` (``OmegaConf.to_container``).

    :raises ValueError: ``node`` is not an OmegaConf node.
    """
    from omegaconf import OmegaConf

    return OmegaConf.to_container(node, resolve=resolve)


def store_node(group: str, name: str, node, provider: str) -> None:
    """Put ``node`` (a dict or a dataclass) in Hydra's ConfigStore as ``<group>/<name>``, so that
    ``<group>=<name>`` composes it; ``provider`` names who put it there."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(group=group, name=name, node=node, provider=provider)


def store(name: str, schema: type) -> None:
    """Put ``schema`` in Hydra's ConfigStore as ``schema/<name>``."""
    store_node(SCHEMA_GROUP, name, schema, "loop-core")


@dataclasses.dataclass(frozen=True)
class Num:
    """A finite number (``whole``: an integer) within ``[lo, hi]`` (``lo_open`` / ``hi_open``:
    that end excluded; ``None``: no bound). A bool is not a number here."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    whole: bool = False

    def ok(self, value) -> bool:
        import math
        import numbers

        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return False
        if self.whole and not isinstance(value, numbers.Integral):
            return False
        value = float(value)
        if not math.isfinite(value):
            return False
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return self.hi is None or (value < self.hi if self.hi_open else value <= self.hi)

    def text(self) -> str:
        what = "a whole number" if self.whole else "a finite number"
        if self.lo is not None and self.hi is not None:
            return (f"{what} in {'(' if self.lo_open else '['}{self.lo:g}, "
                    f"{self.hi:g}{')' if self.hi_open else ']'}")
        if self.lo is not None:
            return f"{what} {'>' if self.lo_open else '>='} {self.lo:g}"
        if self.hi is not None:
            return f"{what} {'<' if self.hi_open else '<='} {self.hi:g}"
        return what


@dataclasses.dataclass(frozen=True)
class Flag:
    """``true`` or ``false`` (a bool: the string ``'false'`` is not one)."""

    def ok(self, value) -> bool:
        return isinstance(value, bool)

    def text(self) -> str:
        return "true or false"


@dataclasses.dataclass(frozen=True)
class Each:
    """A list of values each fitting ``rule``, of ``min_len`` to ``max_len`` entries."""

    rule: Any
    min_len: int = 0
    max_len: int | None = None

    def ok(self, value) -> bool:
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Iterable):
            return False
        value = list(value)
        return (self.min_len <= len(value) <= (self.max_len or len(value))
                and all(self.rule.ok(v) for v in value))

    def text(self) -> str:
        size = (f"{self.min_len} to {self.max_len}" if self.max_len else f"at least {self.min_len}")
        return f"a list of {size} entries, each {self.rule.text()}"


def check_values(values, where: str, rules: Mapping[str, Any],
                 error: Callable[[str], Exception] = ConfigError,
                 note: Mapping[str, str] | None = None
                 ) -> None:
    """Raise ``error("<where>.<key>=<value>: expected <rule>")`` for the first key of ``rules``
    whose value (an attribute of ``values``, or its item for a mapping, whose absent keys keep
    their defaults and are not checked) does not fit its rule (:class:`Num`, :class:`Flag`,
    :class:`Each`; ``None`` is checked too); ``note[key]`` is added to the message (what the
    option means)."""
    for key, rule in rules.items():
        if isinstance(values, Mapping):
            if key not in values:
                continue
            value = values[key]
        else:
            value = getattr(values, key)
        if not rule.ok(value):
            extra = f" ({note[key]})" if note and key in note else ""
            raise error(f"{where}.{key}={value!r}: expected {rule.text()}{extra}")


__all__ = ["SCHEMA_GROUP", "Each", "Flag", "Num", "check", "check_values", "schema_from_defaults",
           "schema_of", "store", "store_node", "to_container"]
