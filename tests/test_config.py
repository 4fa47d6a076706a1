"""Every config file composes: each primary config, and each option of each group."""

from __future__ import annotations

from pathlib import Path

import pytest

from loop_core.paths import conf_dir

CONF = conf_dir()
PRIMARY = sorted(p.stem for p in CONF.glob("*.yaml"))
# The primary config that pulls in each group (groups a command uses).
GROUP_HOST = {"detector": "train", "train": "train", "wrapper": "train", "dataset": "config",
              "codec": "config", "servo": "servo"}


def group_options():
    for group_dir in sorted(p for p in CONF.iterdir() if p.is_dir()):
        for option in sorted(group_dir.glob("*.yaml")):
            yield group_dir.name, option.stem


@pytest.mark.parametrize("name", PRIMARY)
def test_primary_config_composes(compose, name):
    cfg = compose(name)
    assert "seed" in cfg  # every command starts from conf/config.yaml


@pytest.mark.parametrize("group,option", list(group_options()))
def test_group_option_composes(compose, group, option):
    if group == "experiment":
        text = (CONF / group / f"{option}.yaml").read_text()
        assert "# @package _global_" in text, "experiments are global patches"
        host = text.split("# host:", 1)[1].split()[0] if "# host:" in text else "train"
        cfg = compose(host, [f"experiment={option}"])
        assert cfg is not None
        return
    host = GROUP_HOST.get(group)
    assert host is not None, f"add the group {group!r} to GROUP_HOST in this test"
    cfg = compose(host, [f"{group}={option}"])
    assert group in cfg


def test_codec_override_the_hydra_way(compose):
    cfg = compose("train", ["codec.angle_step=20", "wrapper.nms=per_expanded_class"])
    assert cfg.codec.angle_step == 20
    assert cfg.wrapper.nms == "per_expanded_class"
    assert cfg.wrapper.u2o == cfg.codec.u2o  # interpolated from the codec
