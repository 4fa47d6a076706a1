"""Shared fixtures: Hydra compose on LOOP's search path, plugin registries built by hand."""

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
    from loop_core.config import compose as loop_compose

    def _compose(config_name: str = "config", overrides=()):
        return loop_compose(config_name, list(overrides))

    return _compose
