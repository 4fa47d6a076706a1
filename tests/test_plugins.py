"""The plugin system: registry errors, entry-point loading, every hook tested."""

from __future__ import annotations

import ast
import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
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


def test_hook_loop_config_dirs(tmp_path):
    """A plugin's config folder joins the search path and its yaml files become presets."""
    (tmp_path / "detector").mkdir()
    (tmp_path / "detector" / "dup_small.yaml").write_text("defaults:\n  - dup\n  - _self_\na: 3\n")

    class Presets:
        @hookimpl
        def loop_config_dirs(self):
            return [tmp_path]

    pm = make_plugin_manager(load_entry_points=False)
    pm.register(OnePlugin())
    pm.register(Presets())
    registry = build_registry(pm, store_configs=False)
    dirs = registry.config_dirs()
    assert dirs[0] == "pkg://loop_core.conf"  # the core's, registered first as an internal plugin
    assert dirs[1] == f"file://{tmp_path.resolve()}"
    preset = next(p for p in registry.presets("detector") if p.name == "dup_small")
    assert preset.extends == "dup" and preset.group == "detector"
    assert "demo" in registry.preset_names("dataset")  # the core's own group options


def test_a_preset_shipped_twice_or_named_like_a_plugin_is_a_loud_error(tmp_path):
    for folder in ("a", "b"):
        (tmp_path / folder / "detector").mkdir(parents=True)
        (tmp_path / folder / "detector" / "same.yaml").write_text("x: 1\n")
    registry = Registry(store_configs=False)
    registry.add_config_dir(tmp_path / "a")
    with pytest.raises(RegistryError, match=r"duplicate preset detector=same.*rename one"):
        registry.add_config_dir(tmp_path / "b")
    registry = Registry(store_configs=False)
    registry.add("same", _factory, {})
    with pytest.raises(RegistryError, match="has the name of the registered plugin"):
        registry.add_config_dir(tmp_path / "a")
    with pytest.raises(RegistryError, match="does not exist"):
        registry.add_config_dir(tmp_path / "missing")


def test_the_core_takes_the_plugin_path():
    """The core's formats and configs come from its internal plugin, registered before any
    entry point, through the same hooks (no short-circuit past the manager)."""
    from loop_core import builtin
    from loop_core.data.formats import CORE_FORMATS

    pm = make_plugin_manager(load_entry_points=False)
    assert pm.get_plugin("loop_core.builtin") is builtin
    assert dataset_formats(pm) == CORE_FORMATS
    assert build_registry(pm, store_configs=False).config_dirs() == ["pkg://loop_core.conf"]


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


def test_fixture_plugin_ships_a_preset(installed_fixture_plugin):
    out = _loop("plugins")
    assert out.returncode == 0, out.stderr
    row = next(line for line in out.stdout.splitlines() if line.startswith("fcos_small"))
    assert row.split()[1:3] == ["fcos_tiny", "loop-fcos-tiny"]
    assert "pkg://loop_fcos_tiny.conf/detector/fcos_small.yaml" in row
    job = _loop("train", "detector=fcos_small", "--cfg", "job")
    assert job.returncode == 0, job.stderr
    assert "name: fcos_tiny" in job.stdout and "channels: 16" in job.stdout
    help_ = _loop("train", "--help")
    assert "fcos_small" in next(line for line in help_.stdout.splitlines()
                                if line.strip().startswith("detector"))


def test_fixture_plugin_ships_a_dataset_format(installed_fixture_plugin, tmp_path):
    """The plugin's format is first class: listed, sniffed and read by the installed loop."""
    from loop_core.data.toy import make_toy_dataset
    from loop_fcos_tiny import obb_csv

    toy = make_toy_dataset(tmp_path / "src", scenes=2, frames=2, size=(64, 48), instances=2)
    obb_csv.write(toy, tmp_path / "csv")
    out = _loop("plugins")
    assert any(line.startswith("obb_csv ") for line in out.stdout.splitlines()), out.stdout
    script = ("import sys; from loop_core.data.formats import load_labels, sniff_format;"
              "p = sys.argv[1]; ds = load_labels(p);"
              "print(sniff_format(p), len(ds.scenes), sum(len(s) for s in ds.scenes), ds.class_names)")
    run = subprocess.run([str(VENV_BIN / "python"), "-c", script, str(tmp_path / "csv")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[:3] == ["obb_csv", "2", "4"]
    assert str(toy.class_names) in run.stdout


def test_a_plugin_format_is_sniffed_before_the_core_formats(tmp_path):
    from loop_core.data.formats import get_format, sniff_format
    from loop_core.data.toy import make_toy_dataset

    sys.path.insert(0, str(FIXTURE_PLUGIN))
    try:
        from loop_fcos_tiny import obb_csv, plugin
    finally:
        sys.path.remove(str(FIXTURE_PLUGIN))
    pm = make_plugin_manager(load_entry_points=False)
    pm.register(plugin)
    formats = dataset_formats(pm)
    assert list(formats)[:5] == ["native", "loop_original", "dota", "yolo_obb", "cvat"]
    toy = make_toy_dataset(tmp_path / "src", scenes=1, frames=2, size=(64, 48), instances=2)
    formats["obb_csv"].write(toy, tmp_path / "csv")
    assert sniff_format(tmp_path / "csv", formats) == "obb_csv"
    assert sniff_format(tmp_path / "csv" / "labels.csv", formats) == "obb_csv"
    back = formats["obb_csv"].read(tmp_path / "csv")
    assert back.class_names == toy.class_names
    assert all(np.allclose(a.obb, b.obb) for a, b in zip(toy.scenes[0].frames, back.scenes[0].frames))
    assert back.scenes[0].meta == toy.scenes[0].meta  # through the LOOP sidecar
    from loop_core.data import FormatError
    with pytest.raises(FormatError, match="pass format= one of: .*obb_csv"):
        (tmp_path / "x").mkdir()
        sniff_format(tmp_path / "x", formats)
    with pytest.raises(ValueError, match="unknown dataset format"):
        get_format("obb_csv_not_installed")
