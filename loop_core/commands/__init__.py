"""One module per ``loop`` command.

Each module ``loop_core.commands.<name>`` defines ``HELP`` (one line for ``loop --help``) and
``main(cfg) -> int | None``, called with the config composed from ``conf/<name>.yaml``.
A command exists, and is listed, only once its module is here.
"""

from __future__ import annotations

import importlib
import pkgutil


def available() -> dict[str, str]:
    """``{command: help line}`` of every command module in this package, sorted by name."""
    out = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        out[info.name] = getattr(module, "HELP", "")
    return out


def load(name: str):
    return importlib.import_module(f"{__name__}.{name}")
