"""The pose stage's options are checked when read (``wrapper.pose``, ``loop_core.pose.options``):
a wrong type, a value not finite or out of range is a ConfigError naming the option and its
range, never a NaN score, a ZeroDivisionError, a huge allocation or a stage that runs while off."""

from __future__ import annotations

import pytest

from loop_core.errors import ConfigError
from loop_core.pose.stage import PoseConfig
from loop_core.wrapper import WrapperConfig

NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("key, value, expected", [
    ("fail_score", NAN, r"a finite number in \[0, 1\]"),
    ("fail_score", -3, r"a finite number in \[0, 1\]"),
    ("fail_score", 1e9, r"a finite number in \[0, 1\]"),
    ("max_scale", 0, r"a finite number in \[1, 100\]"),
    ("max_scale", INF, r"a finite number in \[1, 100\]"),
    ("search_radius", 1e4, r"a finite number in \(0, 5\]"),
    ("search_radius", 0, r"a finite number in \(0, 5\]"),
    ("enabled", "false", "true or false"),
    ("flip", 1, "true or false"),
    ("min_ncc", NAN, r"in \[-1, 1\]"),
    ("min_score", "0.5", r"in \[0, 1\]"),
    ("nms_iou", 2.0, r"in \[0, 1\]"),
    ("max_shift", -1, r"in \(0, 10\]"),
    ("length_start", NAN, r"in \[0, 1\]"),
    ("heading_prior", -0.1, r"in \[0, 2\]"),
    ("search_deg", [], "a list of 1 to 73 entries"),
    ("search_deg", [0.0, NAN], "a list of 1 to 73 entries"),
    ("search_deg", [0.0, 1e6], "each a finite number in \\[-180, 180\\]"),
])
def test_a_nonsense_pose_option_is_refused_with_its_range(key, value, expected):
    for build in (lambda: PoseConfig.from_mapping({key: value}),
                  lambda: WrapperConfig(pose={key: value})):  # wrapper.pose.<key>=<value>
        pattern = f"^wrapper\\.pose\\.{key}=.*: expected .*{expected}"
        with pytest.raises(ConfigError, match=pattern):
            build()


@pytest.mark.parametrize("key, value", [
    ("max_len", 4000), ("max_len", 0), ("max_len", 32.5), ("margin", NAN), ("margin", 1.5),
    ("max_views", 0),
    ("congeal", -1), ("min_visibility", 1.5), ("edge_weight", INF)])
def test_a_nonsense_template_option_is_refused_with_its_range(key, value):
    with pytest.raises(ConfigError, match=f"^wrapper\\.pose\\.learn\\.{key}=.*: expected "):
        PoseConfig.from_mapping({"learn": {key: value}})


def test_the_defaults_and_sensible_values_pass():
    PoseConfig()
    PoseConfig.from_mapping({"fail_score": 0, "max_scale": 1, "search_radius": 5, "enabled": False,
                             "min_ncc": -1, "quarter_ratio": 0, "search_deg": [-20, 0, 20],
                             "learn": {"max_len": 32, "congeal": 0}})


def test_the_dataclasses_defaults_are_wrapper_default_yaml(compose):
    """One place for each default: conf/wrapper/default.yaml's pose block lists every option of
    :class:`PoseConfig` (and its ``learn`` block every :class:`TemplateConfig` field) with the
    dataclasses' own values, so the YAML documents what runs and cannot drift from it."""
    import dataclasses

    from loop_core.model_io import to_plain
    from loop_core.pose.templates import TemplateConfig

    pose = to_plain(compose("train", []).wrapper.pose)
    fields = {f.name for f in dataclasses.fields(PoseConfig)}
    assert set(pose) == fields
    learn = pose.pop("learn")
    assert PoseConfig.from_mapping(pose) == PoseConfig()
    assert TemplateConfig(**learn) == TemplateConfig()
    assert set(learn) == {f.name for f in dataclasses.fields(TemplateConfig)}
