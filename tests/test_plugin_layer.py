"""The plugin layer of issue 18: configs on LOOP's search path, user folders, typed contracts,
structured-config option checks, experiments scoped to their command, the plugin-author kit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from loop_core import contracts
from loop_core.config import compose, search_path

VENV_BIN = Path(sys.executable).parent
LOOP = VENV_BIN / "loop"


def _loop(*args, cwd=None, env=None, timeout=300):
    return subprocess.run([str(LOOP), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env=env)


# -- the search path -------------------------------------------------------------------------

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

    from loop_core.paths import conf_dir
    from loop_core.plugins import default_registry

    default_registry()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = hydra_compose("train", ["detector=ssdlite"])
    assert cfg.detector.name == "ssd" and cfg.detector.variant.startswith("ssdlite")


# -- experiments belong to their command -----------------------------------------------------

def test_an_experiment_of_compare_is_refused_by_train():
    out = _loop("train", "experiment=demo")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "loop compare experiment=demo" in out.stderr
    cfg = compose("compare", ["experiment=demo"])
    assert list(cfg.steps) == [10]


# -- typed contracts --------------------------------------------------------------------------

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


def test_kit_round_trips_a_core_format(tmp_path):
    from loop_core.data.formats import CORE_FORMATS
    from loop_core.data.toy import make_toy_dataset
    from loop_core.kit.testing import check_format_round_trip

    toy = make_toy_dataset(tmp_path / "src", scenes=1, frames=2, size=(64, 48), instances=2)
    check_format_round_trip(CORE_FORMATS["native"], toy, tmp_path / "native")


def test_the_kit_is_the_formats_own_code():
    from loop_core.data.formats import _common
    from loop_core.kit import formats

    assert formats.WritePlan is _common.WritePlan and formats.Format is _common.Format


# -- structured-config option checks ---------------------------------------------------------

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
