"""Where LOOP's own configuration folder is (package data: ``loop_core/conf``).

The configs a command composes come from a search path of several folders (the user's, the
core's, the plugins'): see :mod:`loop_core.config`; :func:`conf_dir` is only the core's.
"""

from __future__ import annotations

from pathlib import Path

#: The folder above the package (a source checkout's root, or site-packages for a wheel).
REPO_ROOT = Path(__file__).resolve().parents[1]
#: The core's configs, shipped inside the package (Hydra's ``pkg://loop_core.conf``).
CORE_CONF_DIR = Path(__file__).resolve().parent / "conf"


def conf_dir() -> Path:
    """The core's config folder (``loop_core/conf``, inside the installed package).

    Compose a command's config with :func:`loop_core.config.compose`, which also finds the
    plugins' presets and the user's folders; this folder alone knows no detector preset.
    """
    if not (CORE_CONF_DIR / "config.yaml").is_file():  # pragma: no cover - a broken install
        raise FileNotFoundError(
            f"LOOP's config folder {CORE_CONF_DIR} has no config.yaml: the installation is "
            f"incomplete (reinstall loop-core; its configs are package data)")
    return CORE_CONF_DIR


def as_entry(path: str | Path) -> str:
    """A search-path entry: ``pkg://...`` and ``file://...`` as they are, a plain path as
    ``file://<absolute path>``."""
    text = str(path)
    if "://" in text:
        return text
    return f"file://{Path(text).expanduser().resolve()}"


def resolve_dir(entry: str) -> Path | None:
    """The local folder of a search-path entry (``pkg://a.b`` through importlib), or None."""
    if entry.startswith("file://"):
        return Path(entry[len("file://"):])
    if entry.startswith("pkg://"):
        import importlib.resources

        module = entry[len("pkg://"):].strip("/").replace("/", ".")
        try:
            return Path(str(importlib.resources.files(module)))
        except (ModuleNotFoundError, TypeError):
            return None
    return Path(entry)
