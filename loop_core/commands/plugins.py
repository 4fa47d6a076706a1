"""``loop plugins``: a table of the discovered detector and baseline plugins."""

from __future__ import annotations

HELP = "list the installed detector and baseline plugins (name, kind, distribution, version, module)"


def table(registry) -> str:
    rows = [("name", "kind", "distribution", "version", "module")]
    rows += [(e.name, e.kind, e.distribution, e.version, e.module) for e in registry.entries()]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main(cfg) -> int:
    from loop_core.plugins import default_registry

    registry = default_registry()
    if not len(registry):
        print("no plugins installed (see README, 'Write your own detector plugin')")
        return 0
    print(table(registry))
    return 0
