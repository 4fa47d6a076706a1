"""A method of a comparison, typed: a LOOP model (angle step, synthetic training data, detector
preset) or a baseline plugin, with its id and its labels.

The id is the method's name in cells, folders and ``results.json`` (``loop_10``, ``loop_10_S``,
``loop_10@ssdlite``, ``sift``); :meth:`Method.parse` is the one place that reads it, and
:attr:`Method.label` / :attr:`Method.latex` the one place that writes its table labels
(``LOOP_10^S ssdlite``, ``$\\mathrm{LOOP}_{10}^S$``, ``SIFT``).
"""

from __future__ import annotations

from dataclasses import dataclass

KINDS = ("loop", "baseline")
SYNTHETIC_SUFFIX = "_S"


@dataclass(frozen=True)
class Method:
    """:param kind: ``loop`` or ``baseline``. :param step: a LOOP model's angle step (degrees).
    :param synthetic: a LOOP model trained on the stitched variant (LOOP^S).
    :param detector: a LOOP model's detector preset when several are compared (``None``: the
        run's own detector). :param name: a baseline's plugin name."""

    kind: str
    step: float | None = None
    synthetic: bool = False
    detector: str | None = None
    name: str | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"method kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind == "loop" and self.step is None:
            raise ValueError("a LOOP method needs its angle step")
        if self.kind == "baseline" and not self.name:
            raise ValueError("a baseline method needs its plugin name")

    @classmethod
    def loop(cls, step: float, synthetic: bool = False, detector: str | None = None) -> "Method":
        return cls("loop", float(step), bool(synthetic), detector or None)

    @classmethod
    def baseline(cls, name: str) -> "Method":
        return cls("baseline", name=str(name))

    @classmethod
    def parse(cls, method_id: str) -> "Method":
        """``loop_10_S@ssdlite`` -> ``Method.loop(10, True, "ssdlite")``; ``sift`` -> a baseline."""
        text = str(method_id)
        if not text.startswith("loop_"):
            return cls.baseline(text)
        base, _, detector = text.partition("@")
        rest = base[len("loop_"):]
        synthetic = rest.endswith(SYNTHETIC_SUFFIX)
        try:
            step = float(rest.removesuffix(SYNTHETIC_SUFFIX))
        except ValueError:
            raise ValueError(f"method {text!r}: expected loop_<step>[_S][@<detector>]") from None
        return cls.loop(step, synthetic, detector or None)

    @property
    def is_loop(self) -> bool:
        return self.kind == "loop"

    @property
    def base_id(self) -> str:
        """The id without the detector (``loop_10_S``)."""
        if not self.is_loop:
            return str(self.name)
        return f"loop_{self.step:g}" + (SYNTHETIC_SUFFIX if self.synthetic else "")

    @property
    def id(self) -> str:
        """``loop_10``, ``loop_10_S``, ``loop_10@ssdlite``, ``sift``."""
        return self.base_id if not (self.is_loop and self.detector) else f"{self.base_id}@{self.detector}"

    @property
    def label(self) -> str:
        """``LOOP_10``, ``LOOP_10^S``, ``LOOP_10 ssdlite``, ``SIFT``."""
        if not self.is_loop:
            return str(self.name).upper()
        label = f"LOOP_{self.step:g}" + ("^S" if self.synthetic else "")
        return f"{label} {self.detector}" if self.detector else label

    @property
    def latex(self) -> str:
        """``$\\mathrm{LOOP}_{10}^S$`` (with the detector after it, underscores escaped)."""
        if not self.is_loop:
            return str(self.name).upper()
        sup = r"^S" if self.synthetic else ""
        label = rf"$\mathrm{{LOOP}}_{{{self.step:g}}}{sup}$"
        return f"{label} " + self.detector.replace("_", r"\_") if self.detector else label

    def __str__(self) -> str:
        return self.id


__all__ = ["Method"]
