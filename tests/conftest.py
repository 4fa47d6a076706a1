"""Shared fixtures: Hydra compose against conf/, plugin registries built by hand."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite trains on the CPU wherever it runs (its exactness tests are CPU facts: a GPU's sums are
# not bit-reproducible); tests/test_device.py names `cuda` where it means the GPU.
os.environ.setdefault("LOOP_DEVICE", "cpu")


@pytest.fixture
def compose():
    """``compose(config_name, overrides)`` against LOOP's conf/ with the installed plugins."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from loop_core.paths import conf_dir
    from loop_core.plugins import default_registry

    default_registry()  # plugins' configs into Hydra's ConfigStore

    def _compose(config_name: str = "config", overrides=()):
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            return hydra_compose(config_name=config_name, overrides=list(overrides))

    return _compose
