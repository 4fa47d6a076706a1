"""The ``loop`` console script: ``loop <command> [hydra overrides]``.

Each command composes its config from ``<command>.yaml`` of the core's configs
(``loop_core/conf/``, which starts from ``config.yaml``) with Hydra, so overrides, ``--cfg job``,
``--info`` and multirun (``-m``) work the Hydra way, with Hydra's flags anywhere among the
overrides. ``loop <command> --help`` shows the command's own options, the options common to every
command and the config groups; ``--hydra-help`` is Hydra's. Plugins are loaded first, so their
configs exist as ``detector=<name>`` and their config folders (presets) are on Hydra's search
path (``loop_core.config``: ``--config-dir DIR``, ``$LOOP_CONF`` and ``hydra.searchpath=[...]``
add the user's own folders, which override the shipped ones).

Multirun jobs get their own output folders: a job's ``out`` becomes ``<out>/<swept key=value,...>``
(Hydra's ``override_dirname`` of the swept keys only), unless ``out`` is itself swept.
"""

from __future__ import annotations

import sys

from loop_core import commands
from loop_core.registry import HOW_TO_INSTALL

#: Options every command has (``conf/config.yaml``); `+key=` on one of them is a mistake.
COMMON_OPTIONS = ("seed", "progress", "runs_dir", "device")


def _usage(available: dict[str, str]) -> str:
    width = max((len(n) for n in available), default=0)
    lines = ["usage: loop <command> [hydra overrides] [--help] [-m]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, help_ in available.items()]
    lines += ["", "Run `loop <command> --help` for a command's options, e.g. `loop train --help`."]
    return "\n".join(lines)


def _check_detector_override(args: list[str], user_dirs=()) -> str | None:
    """An error message when ``detector=<name>`` names no registered plugin or preset."""
    from loop_core.config import group_options
    from loop_core.plugins import default_registry

    registry = default_registry()
    presets = set(group_options("detector", user_dirs)) | set(registry.preset_names("detector"))
    known = set(registry.names()) | presets
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and key.lstrip("+~") in ("detector", "detectors"):
            # a multirun sweep (detector=a,b) or `loop compare detectors=[a,b]` lists several
            for name in value.strip("[]").split(","):
                name = name.strip()
                if name and name not in known:
                    return (f"unknown detector {name!r}. Available detectors: "
                            f"{', '.join(sorted(known))}. {HOW_TO_INSTALL}")
    return None


# -- Hydra's flags anywhere among the overrides ------------------------------------------------

def split_hydra_args(args: list[str]) -> tuple[list[str], list[str]]:
    """``(hydra flags with their values, overrides)``: the flags may come anywhere.

    Hydra's own parser (argparse, one positional ``overrides`` list) rejects overrides that come
    after a flag; this walks Hydra's option table instead, so ``loop train a=1 -m b=2,3`` works.
    A flag with an optional value (``--info [all|config|...]``) takes the next word only when it
    is one of its choices.
    """
    from loop_core.config import hydra_flags

    takes = hydra_flags()  # option string -> (nargs, choices)
    flags, overrides = [], []
    i = 0
    while i < len(args):
        arg = args[i]
        option = arg.split("=", 1)[0]
        if arg.startswith("-") and option in takes:
            flags.append(arg)
            nargs, choices = takes[option]
            wants_value = "=" not in arg and i + 1 < len(args)
            if wants_value and nargs is None:  # a required value: --cfg job, -cn NAME
                flags.append(args[i + 1])
                i += 1
            elif wants_value and nargs == "?" and choices and args[i + 1] in choices:
                flags.append(args[i + 1])
                i += 1
        else:
            overrides.append(arg)
        i += 1
    return flags, overrides


def sweep_keys(overrides: list[str]) -> tuple[list[str], list[str]]:
    """``(swept keys, other keys)`` of the overrides; the others are left out of a multirun job's
    folder name (``hydra.job.override_dirname``)."""
    from loop_core.config import override_keys

    parsed = override_keys(overrides)
    swept = sorted({key for key, sweeps in parsed if sweeps})
    return swept, sorted({key for key, _ in parsed} - set(swept))


def experiment_hosts(user_dirs=()) -> list[str]:
    """The commands whose primary config composes the ``experiment`` group (``loop compare``)."""
    import yaml

    from loop_core.config import find

    hosts = []
    for name in commands.available():
        try:
            data = yaml.safe_load(find(f"{name}.yaml", user_dirs).read_text()) or {}
        except Exception:  # a command without a config of its own
            continue
        for entry in data.get("defaults", []) or []:
            if isinstance(entry, dict) and any(k.split(" ")[-1] == "experiment" for k in entry):
                hosts.append(name)
    return hosts


def _check_experiment(name: str, args: list[str], user_dirs=()) -> str | None:
    """``experiment=`` belongs to the commands that compose experiments (``loop compare``): on
    another command it would patch in keys that command does not have."""
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and key.lstrip("+~") == "experiment":
            hosts = experiment_hosts(user_dirs)
            if name in hosts:
                return None
            run = " or ".join(f"`loop {h} experiment={value}`" for h in hosts) or "(none)"
            return (f"experiments configure {', '.join(f'loop {h}' for h in hosts)}, not "
                    f"`loop {name}`: run {run}, or give `loop {name}` the overrides you need")
    return None


def _check_common_options(args: list[str]) -> str | None:
    """``+progress=false`` adds a key that exists already: Hydra would refuse it obscurely."""
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and key.startswith("+") and not key.startswith("++") and key[1:] in COMMON_OPTIONS:
            return (f"{key[1:]} is an option of every command; write {key[1:]}={value} "
                    f"(without the +)")
    return None


# -- `loop <command> --help` -------------------------------------------------------------------

def _own_options(path) -> list[str]:
    """The lines of a command's yaml file after its ``defaults:`` list (the command's options)."""
    lines = path.read_text().splitlines()
    out, in_defaults = [], False
    for line in lines:
        if line.startswith("defaults:"):
            in_defaults = True
            continue
        if in_defaults and (line.startswith(" ") or line.startswith("-") or not line.strip()):
            continue
        in_defaults = False
        if line.startswith("hydra:"):
            break  # the rest configures Hydra itself, not the command
        out.append(line)
    while out and not out[-1].strip():
        out.pop()
    return out


def _groups(name: str, user_dirs=()) -> list[tuple[str, str, list[str]]]:
    """``(group, default, options)`` of the config groups a command composes (options from every
    folder of the search path: the core's, the plugins' presets, the user's)."""
    import yaml

    from loop_core.config import find, group_options, groups
    from loop_core.plugins import default_registry

    known = groups(user_dirs) | {"detector"}
    chosen: dict[str, str] = {}
    for file in ("config.yaml", f"{name}.yaml"):
        for entry in yaml.safe_load(find(file, user_dirs).read_text()).get("defaults", []):
            if isinstance(entry, dict):
                for key, value in entry.items():
                    group = key.split(" ")[-1]
                    if not group.startswith(("override", "hydra")) and group in known:
                        chosen[group] = "none" if value is None else str(value)
    rows = []
    for group, default in chosen.items():
        options = set(group_options(group, user_dirs))
        if group == "detector":
            options |= set(default_registry().names("detector"))
        rows.append((group, default, sorted(options)))
    return rows


def _option_comments(group: str, option: str, user_dirs=()) -> dict[str, str]:
    """``{key: comment}`` of the top-level keys of ``conf/<group>/<option>.yaml`` and of the
    options of the same group it builds on (its ``defaults``), the most specific file first."""
    import re

    import yaml

    from loop_core.config import find
    from loop_core.errors import ConfigError

    comments: dict[str, str] = {}
    todo, seen = [option], set()
    while todo:
        current = todo.pop(0)
        if current in seen:
            continue
        seen.add(current)
        try:
            text = find(f"{group}/{current}.yaml", user_dirs).read_text()
        except ConfigError:
            continue
        for match in re.finditer(r"^(\w+):[^#\n]*#\s*(.+)$", text, flags=re.M):
            comments.setdefault(match.group(1), match.group(2).strip())
        for entry in (yaml.safe_load(text) or {}).get("defaults", []):
            if isinstance(entry, str) and entry != "_self_":
                todo.append(entry)
    return comments


def _group_keys(name: str, groups, user_dirs=(), overrides=()) -> list[str]:
    """``group.key: value  # comment`` of the composed command's config groups (``train.epochs``,
    ``dataset.root``) with the command line's ``overrides``: their top-level keys; a nested
    block as one line with its size."""
    from loop_core.config import compose, is_dict_node, is_list_node, raw_value, to_container

    searchpath = [f"hydra.searchpath=[{','.join(map(str, user_dirs))}]"] if user_dirs else []
    try:
        cfg = compose(name, [*searchpath, *overrides])
    except Exception:  # noqa: BLE001 - the help still lists the groups without their keys
        return []
    lines = []
    for group, default, _ in groups:
        node = cfg.get(group)
        if not is_dict_node(node) or default in ("none", "null"):
            continue  # no option chosen: its keys are the command's own (conf/servo.yaml's servo)
        comments = _option_comments(group, default, user_dirs)
        for key in node:
            try:
                value = node[key]
            except Exception:  # noqa: BLE001 - an interpolation that resolves only at run time
                value = raw_value(node, key)
            if is_dict_node(value):
                text = f"{group}.{key}.*  ({len(value)} options; `--cfg job` prints them)"
            else:
                shown = to_container(value, resolve=False) if is_list_node(value) else value
                text = f"{group}.{key}: {'null' if shown is None else shown}"
            if key in comments:
                text = f"{text:<40}  # {comments[key]}"
            lines.append("  " + text)
    return lines


def command_help(name: str, user_dirs=(), overrides=()) -> str:
    """``loop <name> --help``: what the command does, its own options first, then the rest; the
    groups' options as the command line's ``overrides`` choose them (``detector=ssd --help``)."""
    from loop_core.config import find

    help_line = commands.available()[name]
    lines = [f"loop {name}: {help_line}", "",
             f"usage: loop {name} [key=value ...] [-m] [--cfg job] [--info] [--hydra-help]", "",
             f"options of `loop {name}` (conf/{name}.yaml):"]
    lines += ["  " + line if line.strip() else ""
              for line in _own_options(find(f"{name}.yaml", user_dirs))]
    lines += ["", "options of every command (conf/config.yaml):"]
    lines += ["  " + line for line in _own_options(find("config.yaml", user_dirs))
              if line.split(":")[0] in COMMON_OPTIONS]
    groups = _groups(name, user_dirs)
    if groups:
        lines += ["", "config groups (choose with group=option; each option is conf/<group>/<option>.yaml):"]
        width = max(len(g) for g, _, _ in groups)
        lines += [f"  {g:<{width}}  default {d}; options: {', '.join(o)}" for g, d, o in groups]
        chosen = dict(o.split("=", 1) for o in overrides if "=" in o and "." not in o.split("=")[0])
        groups = [(g, chosen.get(g, d), o) for g, d, o in groups]
        keys = _group_keys(name, groups, user_dirs, overrides)
        if keys:
            lines += ["", "options of the chosen groups (set any with group.key=value, e.g. "
                          "dataset.root=PATH train.epochs=50):"]
            lines += keys
    lines += ["", f"`loop {name} [overrides] --cfg job` prints the whole composed config, "
              f"`-m key=a,b` sweeps (each job in its own out folder), `--hydra-help` is Hydra's help."]
    return "\n".join(lines)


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
    flags, overrides = split_hydra_args(rest)
    from loop_core.config import split_searchpath_override
    from loop_core.errors import UserError

    try:
        user_dirs, overrides = split_searchpath_override(overrides)
        user_dirs = [*_config_dir_flag(flags), *user_dirs]
    except UserError as exc:
        print(f"loop {name}: {exc}", file=sys.stderr)
        return 2
    if "--help" in flags or "-h" in flags:
        try:
            print(command_help(name, user_dirs, overrides), flush=True)
        except BrokenPipeError:  # `loop label --help | head`
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    try:
        error = (_check_detector_override(overrides, user_dirs) or _check_common_options(overrides)
                 or _check_experiment(name, overrides, user_dirs))
    except UserError as exc:  # e.g. a plugin's preset that clashes with another's
        error = str(exc)
    if error:
        print(f"loop {name}: {error}", file=sys.stderr)
        return 2
    return run_hydra(name, overrides, flags, user_dirs)


def _config_dir_flag(flags: list[str]) -> list[str]:
    """The folder of Hydra's ``--config-dir DIR`` / ``-cd DIR`` flag (for LOOP's own listings;
    Hydra itself puts it at the head of its search path)."""
    for i, flag in enumerate(flags):
        for option in ("--config-dir", "-cd"):
            if flag == option and i + 1 < len(flags):
                return [flags[i + 1]]
            if flag.startswith(option + "="):
                return [flag.split("=", 1)[1]]
    return []


def _job_out(cfg) -> None:
    """In a multirun job, ``cfg.out`` gets the job's own sub-folder (named by its swept keys)."""
    from loop_core.config import multirun_job, unlocked

    job = multirun_job()
    if job is None or cfg.get("out") is None:
        return
    dirname, num = job
    sub = dirname or f"job{num}"
    with unlocked(cfg):
        cfg.out = f"{cfg.out}/{sub}"
    print(f"[multirun] job {num}: out={cfg.out}")


def run_hydra(name: str, args: list[str], flags: list[str] = (), user_dirs=()) -> int:
    """Compose ``<name>.yaml`` with ``args`` through ``hydra.main`` and run the command.

    The primary config is looked up on LOOP's search path (``loop_core.config.search_path``:
    the user's folders, the checkout's ``conf/``, the core's ``pkg://loop_core.conf``, the
    plugins' folders), given to Hydra as its ``hydra.searchpath``.
    """
    from loop_core.config import activate, run_main, set_user_dirs
    from loop_core.plugins import default_registry

    module = commands.load(name)
    status = {"code": 0}

    def task(cfg):
        from loop_core.errors import UserError

        try:
            if per_job_out:
                _job_out(cfg)
            from loop_core import device

            device.set_default(cfg.get("device"))  # where models train and predict (docs/gpu.md)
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
        status["code"] = max(status["code"], int(code or 0))  # a multirun: the worst job
        return code

    task.__name__ = name
    flag_dirs = _config_dir_flag(list(flags))
    default_registry()
    activate()
    set_user_dirs([d for d in user_dirs if d not in flag_dirs])
    extra = [f"hydra.job.name={name}"]
    per_job_out = False
    if "-m" in flags or "--multirun" in flags:
        swept, others = sweep_keys(list(args))
        per_job_out = "out" not in swept  # `out=a,b`: the jobs have their own folders already
        extra.append("hydra.job.config.override_dirname.exclude_keys=[" + ",".join(others) + "]")
    saved = sys.argv
    sys.argv = [f"loop {name}", *flags, *extra, *args]
    try:
        run_main(name, task)
    except SystemExit as exc:  # Hydra exits on composition errors (after printing them)
        return exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = saved
    return status["code"]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
