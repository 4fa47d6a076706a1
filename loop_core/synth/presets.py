"""Generator parameters (the ``synth:`` node of ``conf/dataset/<preset>.yaml``) and scene plans.

:class:`SynthParams` is the whole recipe of a generated dataset; :func:`plan_scenes` turns it into
the list of scenes (name, background family, split, seed). Scene names are ``<family>_<nn>``;
the held-out scenes are the last scene of their family (``held_out: {simple: wood, hard:
clutter}``), as the paper kept one wood scene (Simple) and one clutter scene (Hard) out of
training.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from loop_core.synth.backgrounds import FAMILIES
from loop_core.synth.camera import PathConfig
from loop_core.synth.nuisance import NuisanceConfig
from loop_core.synth.parts import PART_NAMES
from loop_core.synth.realism import RealismConfig


@dataclass(frozen=True)
class BreakConfig:
    """Options that break the labeller's hypotheses on purpose (all off by default).

    :param tilt_deg: camera tilt amplitude in degrees (hypothesis 1: image plane parallel to the
        table). The ground truth stays exact-as-projected (best-fit rectangle of the projected box).
    :param uneven_heights_mm: parts' top faces at heights drawn in ``[0, this]`` mm (hypothesis 3):
        parallax under Lift and translation.
    :param move_part: one part slides to a new pose in the middle of the video (the scene is no
        longer rigid).
    :param move_frames: over how many frames the part slides.
    """

    tilt_deg: float = 0.0
    uneven_heights_mm: float = 0.0
    move_part: bool = False
    move_frames: int = 8


@dataclass(frozen=True)
class SynthParams:
    """The recipe of a generated dataset (see ``conf/dataset/demo.yaml`` for the documented keys)."""

    seed: int = 0
    scenes: dict = field(default_factory=lambda: {"homogeneous": 2, "wood": 2, "black": 2,
                                                  "clutter": 3})
    held_out: dict = field(default_factory=lambda: {"simple": "wood", "hard": "clutter"})
    frames: int = 110
    width: int = 640
    height: int = 480
    focal_per_width: float = 0.9375
    height_mm: float = 480.0
    parts: tuple = PART_NAMES
    region_mm: tuple = (480.0, 360.0)
    min_gap_mm: float = 8.0
    shadow: float = 0.3
    path: PathConfig = PathConfig()
    nuisance: NuisanceConfig = NuisanceConfig()
    breaks: BreakConfig = BreakConfig()
    realism: RealismConfig = RealismConfig()  # all off here; on in the demo and paper presets

    @classmethod
    def from_dict(cls, d: dict | None) -> "SynthParams":
        """Build from a plain dict (e.g. ``loop_core.config.to_container(cfg.dataset.synth)``);
        unknown keys are an error that lists the valid ones."""
        from loop_core.schema import check

        sub = {"path": PathConfig, "nuisance": NuisanceConfig, "breaks": BreakConfig,
               "realism": RealismConfig}
        d = check(synth_schema(cls), d, "synth", ValueError,
                  unknown=lambda bad, valid, where: (f"unknown synth key {bad[0]!r}; valid keys: "
                                                     f"{', '.join(valid)}"))
        kw = {}
        for name, value in d.items():
            if name in sub:
                value = check(synth_schema(sub[name]), value or {}, f"synth.{name}", ValueError,
                              unknown=lambda bad, valid, where: (
                                  f"unknown {where} keys {bad}; valid: {', '.join(sorted(valid))}"))
                value = sub[name](**{k: tuple(v) if isinstance(v, list) else v
                                     for k, v in value.items()})
            elif isinstance(value, list):
                value = tuple(value)
            kw[name] = value
        if kw.get("parts") in ("all", None):
            kw.pop("parts", None)
        p = cls(**kw)
        p.validate()
        return p

    def validate(self) -> None:
        bad = set(self.scenes) - set(FAMILIES)
        if bad:
            raise ValueError(f"synth.scenes: unknown background families {sorted(bad)}; use "
                             f"{', '.join(FAMILIES)}")
        for split, fam in self.held_out.items():
            if split not in ("simple", "hard"):
                raise ValueError(f"synth.held_out: split {split!r} must be 'simple' or 'hard'")
            if fam is not None and self.scenes.get(fam, 0) < 1:
                raise ValueError(f"synth.held_out.{split}: family {fam!r} has no scene in "
                                 f"synth.scenes; add one or set held_out.{split}: null")
        bad = set(self.parts) - set(PART_NAMES)
        if bad:
            raise ValueError(f"synth.parts: unknown parts {sorted(bad)}; parts are "
                             f"{', '.join(PART_NAMES)}")
        if self.frames < 1 or self.width < 16 or self.height < 16:
            raise ValueError("synth: frames must be >= 1 and width, height >= 16 pixels")
        self.realism.validate()
        lo, hi = self.path.lift
        if not 0 < lo <= hi:
            raise ValueError(f"synth.path.lift must be 0 < lo <= hi, got {self.path.lift}")

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))

    def digest(self) -> str:
        return hashlib.sha1(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def synth_schema(cls) -> type:
    """The structured-config schema of a recipe dataclass (``schema/synth`` for the whole
    :class:`SynthParams`); ``parts`` (a list, or the word ``all``) is checked by ``validate``."""
    from loop_core.schema import schema_of, store

    schema = schema_of(f"{cls.__name__}Schema", cls)
    if cls is SynthParams:
        store("synth", schema)
    return schema


def preset_params(name: str = "demo", **realism) -> SynthParams:
    """The recipe of the dataset preset ``conf/dataset/<name>.yaml`` (its ``defaults`` merged
    first, as Hydra does), with ``realism`` keys overridden (benchmarks and tests)."""
    from loop_core.config import load_option, to_container

    synth = to_container(load_option("dataset", name).synth, resolve=True)
    synth["realism"] = {**(synth.get("realism") or {}), **realism}
    return SynthParams.from_dict(synth)


@dataclass(frozen=True)
class SceneSpec:
    """One scene to generate: ``name``, background ``family``, ``split`` (train/simple/hard),
    ``seed`` (of all its random choices) and ``index`` in the plan."""

    name: str
    family: str
    split: str
    seed: int
    index: int

    @property
    def meta(self) -> dict:
        return {"background": self.family, "split": self.split, "seed": int(self.seed)}


def plan_scenes(params: SynthParams) -> list[SceneSpec]:
    """The scenes of a dataset, families in the order of :data:`FAMILIES`."""
    specs = []
    index = 0
    for family in FAMILIES:
        count = int(params.scenes.get(family, 0))
        for j in range(count):
            split = "train"
            for s, fam in params.held_out.items():
                if fam == family and j == count - 1:
                    split = s
            seed = int(np.random.SeedSequence([int(params.seed), index]).generate_state(1)[0])
            specs.append(SceneSpec(f"{family}_{j:02d}", family, split, seed, index))
            index += 1
    return specs
