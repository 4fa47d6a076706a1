"""``loop plugins``: what the installed plugins contribute: detectors and baselines, presets,
dataset formats (the core's own formats and configs come through the same hooks)."""

from __future__ import annotations

HELP = ("list the installed detector and baseline plugins (name, kind, distribution, version, "
        "module), their presets and the dataset formats")


def _grid(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def table(registry) -> str:
    rows = [("name", "kind", "distribution", "version", "module")]
    rows += [(e.name, e.kind, e.distribution, e.version, e.module) for e in registry.entries()]
    return _grid(rows)


def preset_table(registry) -> str:
    """The detector presets shipped by plugins (``detector=<preset>``)."""
    rows = [("preset", "extends", "distribution", "version", "file")]
    rows += [(p.name, p.extends or "-", p.distribution, p.version,
              f"{p.config_dir}/{p.group}/{p.name}.yaml")
             for p in registry.presets("detector")]
    return _grid(rows) if len(rows) > 1 else "(no detector presets)"


def format_table(formats: dict) -> str:
    from loop_core.contracts import format_description

    rows = [("format", "module", "description")]
    for name, fmt in formats.items():
        module = getattr(getattr(fmt, "module", None), "__name__", None)
        module = module or getattr(getattr(fmt, "read", None), "__module__", "?")
        rows.append((name, module, format_description(fmt)))
    return _grid(rows)


def main(cfg) -> int:
    from loop_core.plugins import dataset_formats, default_registry

    registry = default_registry()
    if not len(registry):
        print("no plugins installed (see docs/plugins.md, 'Write a detector plugin')")
    else:
        print(table(registry))
    print()
    print(preset_table(registry))
    print()
    print(format_table(dataset_formats()))
    return 0
