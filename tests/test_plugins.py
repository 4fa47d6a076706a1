"""The plugin system: registry errors, entry-point loading, every hook tested."""

from __future__ import annotations

import ast
import inspect
import subprocess
import sys
from pathlib import Path

import pytest

from loop_core import hookspecs
from loop_core.hookspecs import hookimpl
from loop_core.plugins import build_registry, dataset_formats, make_plugin_manager
from loop_core.registry import HOW_TO_INSTALL, Registry, RegistryError

TESTS = Path(__file__).resolve().parent
FIXTURE_PLUGIN = TESTS / "fixture_plugin"
VENV_BIN = Path(sys.executable).parent


def _factory(num_classes, cfg):  # a factory for registry tests
    return (num_classes, cfg)


def _other_factory(num_classes, cfg):
    return None


class OnePlugin:
    @hookimpl
    def loop_register_plugins(self, registry):
        registry.add("dup", _factory, {"a": 1})


class SamePlugin:
    @hookimpl
    def loop_register_plugins(self, registry):
        registry.add("dup", _other_factory, {"a": 2})


def test_hook_loop_register_plugins():
    pm = make_plugin_manager(load_entry_points=False)
    pm.register(OnePlugin())
    registry = build_registry(pm, store_configs=False)
    entry = registry.get("dup")
    assert entry.kind == "detector"
    assert entry.config == {"a": 1, "name": "dup", "kind": "detector"}
    assert entry.factory(3, entry.config) == (3, entry.config)


def test_hook_loop_dataset_formats():
    class Formats:
        @hookimpl
        def loop_dataset_formats(self):
            return {"toy": object()}

    pm = make_plugin_manager(load_entry_points=False)
    pm.register(Formats())
    formats = dataset_formats(pm)
    assert "toy" in formats and "native" in formats


def test_every_hook_has_a_test():
    """datasette's rule: a hook without a ``test_hook_<name>`` test fails the suite."""
    hooks = [name for name, fn in inspect.getmembers(hookspecs, inspect.isfunction)
             if name.startswith("loop_")]
    assert hooks, "no hookspecs found"
    tested = set()
    for path in TESTS.rglob("test_*.py"):
        tree = ast.parse(path.read_text())
        tested |= {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    missing = [h for h in hooks if f"test_hook_{h}" not in tested]
    assert not missing, f"hooks without a test_hook_<name> test: {missing}"


def test_every_hook_has_the_project_prefix_and_docs():
    pm = make_plugin_manager(load_entry_points=False)
    for name in pm.hook.__dict__:
        if name.startswith("_"):
            continue
        assert name.startswith("loop_"), name
        doc = getattr(hookspecs, name).__doc__ or ""
        assert len(doc) > 40, f"hook {name} needs a docstring for plugin authors"


def test_duplicate_name_is_a_loud_error():
    pm = make_plugin_manager(load_entry_points=False)
    pm.register(OnePlugin())
    pm.register(SamePlugin())
    with pytest.raises(RegistryError, match=r"duplicate plugin name 'dup'.*Uninstall one"):
        build_registry(pm, store_configs=False)


def test_unknown_name_lists_available_and_how_to_install():
    registry = Registry(store_configs=False)
    registry.add("alpha", _factory, {})
    registry.add("beta", _factory, {}, kind="baseline")
    with pytest.raises(RegistryError) as err:
        registry.get("gamma")
    message = str(err.value)
    assert "unknown detector 'gamma'" in message
    assert "alpha, beta" in message
    assert HOW_TO_INSTALL in message


def test_bad_kind_is_rejected():
    with pytest.raises(ValueError, match="kind must be one of"):
        Registry(store_configs=False).add("x", _factory, {}, kind="segmenter")


def test_registry_stores_config_in_hydra_configstore():
    from hydra.core.config_store import ConfigStore

    Registry(store_configs=True).add("cs_probe_detector", _factory, {"lr": 0.5})
    repo = ConfigStore.instance().repo
    node = repo["detector"]["cs_probe_detector.yaml"].node
    assert node["lr"] == 0.5 and node["name"] == "cs_probe_detector"


def _pip(*args):
    return subprocess.run([str(VENV_BIN / "python"), "-m", "pip", "--disable-pip-version-check",
                           *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def installed_fixture_plugin():
    """Install tests/fixture_plugin into this environment for real; uninstall afterwards."""
    result = _pip("install", "-q", "--no-deps", "--no-build-isolation", "-e", str(FIXTURE_PLUGIN))
    assert result.returncode == 0, result.stderr
    # This process started before the install: let it import the package too, should anything
    # here load the entry points while it is installed.
    sys.path.insert(0, str(FIXTURE_PLUGIN))
    try:
        yield "fcos_tiny"
    finally:
        _pip("uninstall", "-y", "-q", "loop-fcos-tiny")
        sys.path.remove(str(FIXTURE_PLUGIN))


def _loop(*args, timeout=300):
    return subprocess.run([str(VENV_BIN / "loop"), *args], capture_output=True, text=True,
                          timeout=timeout)


def test_fixture_plugin_is_listed_and_selectable(installed_fixture_plugin):
    name = installed_fixture_plugin
    out = _loop("plugins")
    assert out.returncode == 0, out.stderr
    row = next(line for line in out.stdout.splitlines() if line.startswith(name))
    assert row.split()[1:4] == ["detector", "loop-fcos-tiny", "0.1.0"]
    assert "loop_fcos_tiny.plugin" in row
    # the override detector=<name> selects its config node (a fresh process sees the entry point)
    job = _loop("train", f"detector={name}", "--cfg", "job")
    assert job.returncode == 0, job.stderr
    assert f"name: {name}" in job.stdout and "channels: 32" in job.stdout
