"""The ``loop`` console script: ``loop <command> [hydra overrides]``.

Each command composes its config from ``conf/<command>.yaml`` (which starts from
``conf/config.yaml``) with Hydra, so overrides, ``--cfg job``, ``--help`` and multirun (``-m``)
work the Hydra way. Plugins are loaded first, so their configs exist as ``detector=<name>``.
"""

from __future__ import annotations

import sys

from loop_core import commands
from loop_core.registry import HOW_TO_INSTALL


def _usage(available: dict[str, str]) -> str:
    width = max((len(n) for n in available), default=0)
    lines = ["usage: loop <command> [hydra overrides] [--help] [-m]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, help_ in available.items()]
    lines += ["", "Run `loop <command> --help` for a command's options, e.g. `loop train --help`."]
    return "\n".join(lines)


def _check_detector_override(args: list[str]) -> str | None:
    """An error message when ``detector=<name>`` names no registered plugin or preset."""
    from loop_core.paths import conf_dir
    from loop_core.plugins import default_registry

    registry = default_registry()
    presets = {p.stem for p in (conf_dir() / "detector").glob("*.yaml")}
    known = set(registry.names()) | presets
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and key.lstrip("+~") == "detector":
            for name in value.split(","):  # a multirun sweep lists several
                name = name.strip()
                if name and name not in known:
                    return (f"unknown detector {name!r}. Available detectors: "
                            f"{', '.join(sorted(known))}. {HOW_TO_INSTALL}")
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    available = commands.available()
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage(available))
        return 0
    name, rest = argv[0], argv[1:]
    if name not in available:
        print(f"loop: unknown command {name!r}\n\n{_usage(available)}", file=sys.stderr)
        return 2
    error = _check_detector_override(rest)
    if error:
        print(f"loop {name}: {error}", file=sys.stderr)
        return 2
    return run_hydra(name, rest)


def run_hydra(name: str, args: list[str]) -> int:
    """Compose ``conf/<name>.yaml`` with ``args`` through ``hydra.main`` and run the command."""
    import hydra

    from loop_core.paths import conf_dir

    module = commands.load(name)
    status = {"code": 0}

    def task(cfg):
        from loop_core.errors import UserError

        try:
            code = module.main(cfg)
        except SystemExit as exc:  # a command's own "stop with this message"
            if isinstance(exc.code, str):
                print(f"loop {name}: {exc.code}", file=sys.stderr)
                status["code"] = 2
                return None
            raise
        except UserError as exc:  # a bad file, config or option: one line, no traceback
            print(f"loop {name}: {exc}", file=sys.stderr)
            status["code"] = 2
            return None
        status["code"] = int(code or 0)
        return code

    task.__name__ = name
    saved = sys.argv
    sys.argv = [f"loop {name}", f"hydra.job.name={name}", *args]
    try:
        hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name=name)(task)()
    except SystemExit as exc:  # Hydra exits on composition errors (after printing them)
        return exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = saved
    return status["code"]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
