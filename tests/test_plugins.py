"""The plugin system (loop_core.plugins, registry, hookspecs, contracts, config's search path):
registry errors, entry-point loading, every hook tested, configs on LOOP's search path and in
user folders, typed contracts, structured-config option checks, experiments scoped to their
command."""

from __future__ import annotations

import ast
import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from loop_core import contracts, hookspecs
from loop_core.config import compose, search_path
from loop_core.hookspecs import hookimpl
from loop_core.plugins import build_registry, dataset_formats, make_plugin_manager
from loop_core.registry import HOW_TO_INSTALL, Registry, RegistryError
from tests import FIXTURE_PLUGIN, TESTS

VENV_BIN = Path(sys.executable).parent
LOOP = VENV_BIN / "loop"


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


def _loop(*args, cwd=None, env=None, timeout=300):
    return subprocess.run([str(LOOP), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env=env)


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


@pytest.mark.slow  # ~30-40 s of `loop` processes: `make test-slow`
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
    from loop_core.kit.testing import make_toy_dataset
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
    from loop_core.kit.testing import make_toy_dataset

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


# -- the search path ------------------------------------------------------------------------------

def test_search_path_has_the_core_then_the_plugins():
    path = search_path()
    assert "pkg://loop_core.conf" in path
    core = path.index("pkg://loop_core.conf")
    assert path.index("pkg://loop_yolov3.conf") > core  # the bundled presets come from the plugin


def test_the_core_ships_no_detector_preset_and_the_plugin_does():
    from loop_core.paths import conf_dir

    assert not list((conf_dir() / "detector").glob("*.yaml"))
    cfg = compose("train", [])
    assert cfg.detector.name == "yolov3" and cfg.detector.variant == "tiny"  # yolov3_tiny


def test_a_user_folder_overrides_a_shipped_preset_and_adds_options(tmp_path, monkeypatch):
    (tmp_path / "detector").mkdir()
    (tmp_path / "detector" / "yolov3_tiny.yaml").write_text(
        "defaults:\n  - yolov3\n  - _self_\nvariant: tiny\ninput_size: 224\n")
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "mine.yaml").write_text("defaults:\n  - cpu\n  - _self_\nepochs: 3\n")
    for overrides in ([f"hydra.searchpath=[file://{tmp_path}]"], []):
        if not overrides:
            monkeypatch.setenv("LOOP_CONF", str(tmp_path))
        cfg = compose("train", [*overrides, "train=mine"])
        assert cfg.detector.input_size == 224  # the user's file wins over the plugin's
        assert cfg.train.epochs == 3


@pytest.mark.slow  # ~30-40 s of `loop` processes: `make test-slow`
def test_cli_config_dir_and_searchpath_reach_the_listings(tmp_path):
    (tmp_path / "detector").mkdir()
    (tmp_path / "detector" / "my_yolo.yaml").write_text(
        "defaults:\n  - yolov3\n  - _self_\ninput_size: 192\n")
    for flag in (["--config-dir", str(tmp_path)], [f"hydra.searchpath=[file://{tmp_path}]"]):
        job = _loop("train", *flag, "detector=my_yolo", "--cfg", "job", cwd=tmp_path)
        assert job.returncode == 0, job.stderr
        assert "input_size: 192" in job.stdout
    help_ = _loop("train", "--config-dir", str(tmp_path), "--help")
    assert "my_yolo" in help_.stdout
    info = _loop("train", "--info", "searchpath", cwd=tmp_path)
    assert "pkg://loop_core.conf" in info.stdout and "pkg://loop_yolov3.conf" in info.stdout


def test_loop_conf_must_name_folders(tmp_path, monkeypatch):
    from loop_core.errors import ConfigError

    monkeypatch.setenv("LOOP_CONF", str(tmp_path / "missing"))
    with pytest.raises(ConfigError, match="LOOP_CONF"):
        search_path()


def test_old_style_compose_against_conf_dir_sees_the_plugins():
    """``initialize_config_dir(conf_dir())`` (how tests composed before) sees the same path."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from loop_core.config import activate
    from loop_core.paths import conf_dir
    from loop_core.plugins import default_registry

    default_registry()
    activate()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = hydra_compose("train", ["detector=ssdlite"])
    assert cfg.detector.name == "ssd" and cfg.detector.variant.startswith("ssdlite")


def test_a_checkout_conf_folder_overrides_the_package(tmp_path, monkeypatch):
    """In a source checkout, ``conf/`` beside ``loop_core/`` (when it exists) comes before the
    core's packaged configs."""
    import loop_core.config as config

    (tmp_path / "codec").mkdir()
    (tmp_path / "codec" / "default.yaml").write_text(
        "angle_step: 15\nuse_symmetry: true\nu2o: lsq\n")
    monkeypatch.setattr(config, "source_checkout_conf", lambda: tmp_path)
    assert search_path().index(f"file://{tmp_path.resolve()}") < search_path().index(
        "pkg://loop_core.conf")
    cfg = compose("train", [])
    assert cfg.codec.angle_step == 15


# -- experiments belong to their command ----------------------------------------------------------

def test_an_experiment_of_compare_is_refused_by_train():
    out = _loop("train", "experiment=demo")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "loop compare experiment=demo" in out.stderr
    cfg = compose("compare", ["experiment=demo"])
    assert list(cfg.steps) == [10]


# -- typed contracts ------------------------------------------------------------------------------

class _Bare:
    pass


def test_contract_defaults_are_stated_and_applied():
    assert contracts.DETECTOR_OPTIONAL["backbone_is_pretrained"] is False
    bare = _Bare()
    assert contracts.backbone_is_pretrained(bare) is False
    assert contracts.backbone_parameters(bare) == []
    assert contracts.prepare(bare, np.zeros((0, 2))) is False
    assert contracts.can_cache(bare) is False
    assert contracts.format_sniffs(bare, Path(".")) is False
    assert "missing fit()" in contracts.check_baseline(bare)
    assert "missing name (a str)" in contracts.check_format(bare)
    assert any("not callable" in p for p in contracts.check_detector(bare))


def test_bundled_plugins_meet_their_contracts():
    import torch  # noqa: F401  (the detectors need it)

    from loop_core.kit.testing import check_contract
    from loop_core.plugins import dataset_formats, default_registry

    registry = default_registry()
    model = registry.get("yolov3").factory(4, {"variant": "tiny", "width_multiple": 0.25,
                                               "strides": [8, 16], "input_size": 128})
    check_contract(model, "detector")
    assert isinstance(model, contracts.Detector)
    baseline = registry.get("sift").factory(3, None)
    check_contract(baseline, "baseline")
    assert isinstance(baseline, contracts.Baseline) and contracts.can_cache(baseline)
    for fmt in dataset_formats().values():
        check_contract(fmt, "format")
        assert isinstance(fmt, contracts.DatasetFormat)


# -- structured-config option checks --------------------------------------------------------------

def test_plugin_options_refuse_a_mistyped_value():
    from loop_core.registry import plugin_options

    defaults = {"input_size": 416, "variant": "tiny", "anchors": None}
    assert plugin_options({"input_size": 320}, defaults, "p")["input_size"] == 320
    assert plugin_options({"anchors": [[1, 2]]}, defaults, "p")["anchors"] == [[1, 2]]
    with pytest.raises(ValueError, match=r"detector \(p\)\.input_size='big'"):
        plugin_options({"input_size": "big"}, defaults, "p")
    with pytest.raises(ValueError, match="unknown detector option.*'size'"):
        plugin_options({"size": 1}, defaults, "p")


def test_schemas_are_in_the_config_store():
    from hydra.core.config_store import ConfigStore

    from loop_core.labeling.propagate import propagate_schema
    from loop_core.synth.presets import SynthParams, synth_schema
    from loop_core.train import train_schema

    train_schema(), synth_schema(SynthParams), propagate_schema()
    repo = ConfigStore.instance().repo["schema"]
    assert {"train.yaml", "synth.yaml", "propagate.yaml"} <= set(repo)


def test_synth_and_labeller_options_are_type_checked():
    from loop_core.labeling.propagate import Options
    from loop_core.synth.presets import SynthParams

    with pytest.raises(ValueError, match="synth.frames='many'"):
        SynthParams.from_dict({"frames": "many"})
    with pytest.raises(TypeError, match="propagate.nfeatures='x'"):
        Options.from_kwargs(nfeatures="x")
