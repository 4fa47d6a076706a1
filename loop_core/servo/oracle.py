"""A noisy oracle detector: the renderer's exact ground truth plus configurable noise.

It stands in for a trained detector in tests and in the ``servo_oracle`` benchmark, and models
the failure the paper reports: a stateless detector that cannot decide the heading of a
nearly half-turn-symmetric part flips it by 180 degrees from one frame to the next.

Per call and per visible part (visibility >= ``min_visibility``), independently:

* the part is missed with probability ``miss_prob``;
* its centre gets Gaussian noise of ``position_px`` pixels (each axis), its heading Gaussian noise
  of ``angle_deg`` degrees;
* if its class is one of ``flip_parts`` its heading turns by ``pi`` with probability ``flip_prob``;
* its score is ``visibility * U(score_low, 1)`` (so a part cut by the image border is less
  confident, and the most confident part varies from view to view).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from loop_core.schema import Num, check_values
from loop_core.synth.parts import PART_NAMES

DEFAULT_SYMMETRIC = ("artifact_orange", "box_brown")


@dataclass(frozen=True)
class OracleNoise:
    """Noise settings of :class:`OracleDetector` (see the module docstring)."""

    position_px: float = 1.0
    angle_deg: float = 1.0
    flip_prob: float = 0.0
    flip_parts: tuple[str, ...] = DEFAULT_SYMMETRIC
    miss_prob: float = 0.0
    min_visibility: float = 0.5
    score_low: float = 0.6

    def __post_init__(self):
        check_values(self, "oracle", {"position_px": Num(0, 1000), "angle_deg": Num(0, 180),
                                      **{name: Num(0, 1) for name in
                                         ("flip_prob", "miss_prob", "min_visibility",
                                          "score_low")}})
        unknown = [n for n in self.flip_parts if n not in PART_NAMES]
        if unknown:
            raise ValueError(f"oracle.flip_parts: unknown parts {unknown}; parts are: "
                             f"{', '.join(PART_NAMES)}")

    def as_dict(self) -> dict:
        return {"position_px": self.position_px, "angle_deg": self.angle_deg,
                "flip_prob": self.flip_prob, "flip_parts": list(self.flip_parts),
                "miss_prob": self.miss_prob, "min_visibility": self.min_visibility,
                "score_low": self.score_low}


@dataclass
class OracleDetector:
    """``detector(image, truth) -> {"obb" (M,5), "cls" (M,), "score" (M,)}``, classes as indices
    into :data:`loop_core.synth.parts.PARTS`. ``truth`` is ``(obb (N,5), parts (N,), vis (N,))``
    from the simulator; the image is not looked at."""

    noise: OracleNoise = field(default_factory=OracleNoise)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    needs_truth: bool = True

    def __call__(self, image, truth) -> dict:
        obb, parts, vis = (np.asarray(a) for a in truth)
        obb = np.asarray(obb, dtype=np.float64).reshape(-1, 5)
        n = len(obb)
        nz, rng = self.noise, self.rng
        # Draw every random number for every part, always, so that runs stay comparable (the
        # same draws whatever the visibility or which part is the target).
        miss = rng.random(n) < nz.miss_prob
        dxy = rng.normal(0.0, nz.position_px, (n, 2))
        dth = rng.normal(0.0, np.radians(nz.angle_deg), n)
        flip = rng.random(n) < nz.flip_prob
        u = rng.uniform(nz.score_low, 1.0, n)
        flippable = np.isin(np.asarray(parts), [PART_NAMES.index(p) for p in nz.flip_parts])
        keep = (np.asarray(vis, dtype=np.float64) >= nz.min_visibility) & ~miss
        out = obb.copy()
        out[:, :2] += dxy
        out[:, 4] = np.mod(out[:, 4] + dth + np.where(flip & flippable, np.pi, 0.0), 2 * np.pi)
        return {"obb": out[keep], "cls": np.asarray(parts, dtype=np.int64)[keep],
                "score": (np.asarray(vis, dtype=np.float64) * u)[keep]}


__all__ = ["OracleNoise", "OracleDetector", "DEFAULT_SYMMETRIC"]
