"""Many servo runs: scenes, start poses, both laws, and the success table.

Scene ``s`` (of ``scenes``) is a random layout of the cell's parts on a background family drawn
from ``backgrounds`` with a background seed offset by ``background_seed`` (the default offset is
far from the generator's seeds, so the backgrounds are unseen by a model trained on the demo
data, as in the paper's 20 scenes). In every scene each target part is servoed once from a
random start: a random camera yaw (so every start heading appears) and the target's centre at a
random offset of up to ``start_offset`` of the image half-size from the image centre. Both laws
start from the same pose with the same detector and sensor-noise seeds, so their difference is
the law's alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from loop_core.errors import ConfigError
from loop_core.schema import Each, Num, check_values
from loop_core.servo.episode import Episode, ServoConfig, run_episode
from loop_core.servo.grasp import Gripper
from loop_core.servo.sim import EyeInHand, Pose, camera_to_table_velocity
from loop_core.synth.backgrounds import FAMILIES
from loop_core.synth.camera import Camera
from loop_core.synth.parts import PART_NAMES, part_index
from loop_core.synth.realism import RealismConfig
from loop_core.synth.render import Layout, make_layout

DetectorFactory = Callable[[np.random.Generator], Callable]

#: The types and ranges of :class:`CellConfig`'s options (checked when it is made).
CELL_RULES = {
    "width": Num(16, 8192, whole=True), "height": Num(16, 8192, whole=True),
    "focal_per_width": Num(0, 100, lo_open=True), "height_mm": Num(0, lo_open=True),
    "region_mm": Each(Num(0, lo_open=True), 2, 2), "min_gap_mm": Num(0),
    "background_seed": Num(whole=True), "shadow": Num(0, 1), "noise_sigma": Num(0, 255),
    "start_offset": Num(0, 1, hi_open=True)}


@dataclass(frozen=True)
class CellConfig:
    """The simulated cell: camera (as the generator's ``Camera.nominal``), scenes and starts.

    :param parts: part names laid on the table in each scene (``None``: all 12).
    :param targets: the parts servoed in each scene (``None``: every part of ``parts``).
    :param noise_sigma: sensor noise of each view (grey levels).
    :param realism: the generator's appearance effects in every view (a
        :class:`~loop_core.synth.realism.RealismConfig` or its mapping, as ``synth.realism``;
        ``None``: the flat parts). ``conf/servo.yaml`` sets the demo data's.
    """

    width: int = 640
    height: int = 480
    focal_per_width: float = 0.9375
    height_mm: float = 480.0
    parts: tuple[str, ...] | None = None
    targets: tuple[str, ...] | None = None
    region_mm: tuple[float, float] = (480.0, 360.0)
    min_gap_mm: float = 8.0
    backgrounds: tuple[str, ...] = FAMILIES
    background_seed: int = 7919
    shadow: float = 0.3
    noise_sigma: float = 2.0
    start_offset: float = 0.5
    realism: RealismConfig | None = None

    def __post_init__(self):
        if isinstance(self.realism, Mapping):
            object.__setattr__(self, "realism", RealismConfig(**self.realism))
        if self.realism is not None:
            self.realism.validate()
        for group in ("parts", "targets"):
            unknown = [n for n in (getattr(self, group) or ()) if n not in PART_NAMES]
            if unknown:
                raise ValueError(f"cell.{group}: unknown parts {unknown}; parts are: "
                                 f"{', '.join(PART_NAMES)}")
        bad = [b for b in self.backgrounds if b not in FAMILIES]
        if bad or not self.backgrounds:
            raise ValueError(f"cell.backgrounds: {bad or 'empty'}; choose from "
                             f"{', '.join(FAMILIES)}")
        check_values(self, "cell", CELL_RULES)
        for group in ("parts", "targets"):
            if getattr(self, group) is not None and not getattr(self, group):
                raise ConfigError(f"cell.{group}=[]: expected part names, or null for "
                                  f"{'all 12' if group == 'parts' else 'every part of cell.parts'}")
        missing = [n for n in (self.targets or ()) if n not in (self.parts or PART_NAMES)]
        if missing:
            raise ConfigError(f"cell.targets: {missing} not among cell.parts; a target must be "
                              f"laid on the table")

    def camera(self) -> Camera:
        return Camera.nominal(self.width, self.height, self.focal_per_width, self.height_mm)

    def target_names(self) -> tuple[str, ...]:
        if self.targets is not None:
            return tuple(self.targets)
        return tuple(self.parts) if self.parts is not None else PART_NAMES


def start_pose(rng: np.random.Generator, target_xy, camera: Camera, start_offset: float) -> Pose:
    """A camera pose with a uniform random yaw that sees the table point ``target_xy`` (mm) at a
    uniform random offset of up to ``start_offset`` of the image half-size from the centre."""
    yaw = float(rng.uniform(0.0, 2 * np.pi))
    u = rng.uniform(-start_offset, start_offset, 2) * np.array([camera.width, camera.height]) / 2
    offset_mm = camera_to_table_velocity(u / camera.scale(0.0), yaw)
    x, y = np.asarray(target_xy, dtype=np.float64) - offset_mm
    return Pose(float(x), float(y), yaw)


def make_scene(seed: int, index: int, cell: CellConfig) -> tuple[Layout, str, int]:
    """``(layout, background family, background seed)`` of scene ``index``."""
    rng = np.random.default_rng([seed, index])
    names = cell.parts if cell.parts is not None else PART_NAMES
    layout = make_layout(rng, list(names), region_mm=cell.region_mm, min_gap_mm=cell.min_gap_mm)
    family = cell.backgrounds[int(rng.integers(len(cell.backgrounds)))]
    return layout, family, cell.background_seed + 1000 * seed + index


def scene_simulator(seed: int, index: int, cell: CellConfig, **changes) -> tuple[EyeInHand, str, int]:
    """The eye-in-hand simulator of scene ``index`` as the servo runs see it, and the scene's
    background family and seed (:func:`make_scene`).

    :param changes: :class:`~loop_core.servo.sim.EyeInHand` arguments that replace the cell's
        (``background``, ``background_seed``, ``realism``, ``rng``, ...), for probes that change
        one thing at a time."""
    layout, family, bseed = make_scene(seed, index, cell)
    kwargs = dict(background=family, background_seed=bseed, shadow=cell.shadow,
                  noise_sigma=cell.noise_sigma, rng=np.random.default_rng([seed, index, 99]),
                  realism=cell.realism)
    kwargs.update(changes)
    return EyeInHand(layout, cell.camera(), **kwargs), family, bseed


def run_start(seed: int, index: int, layout: Layout, name: str, cell: CellConfig
              ) -> tuple[int, Pose]:
    """Where the run of part ``name`` in scene ``index`` starts: the target's index in
    ``layout`` and the camera's start pose (:func:`start_pose`); pass the pose to
    :meth:`EyeInHand.reset` with a fresh :func:`sensor_rng` for each run from it."""
    cls = part_index(name)
    where = np.nonzero(layout.parts == cls)[0]
    if len(where) == 0:
        raise ValueError(f"target {name} is not among the cell's parts "
                         f"{[PART_NAMES[i] for i in layout.parts]}")
    k = int(where[0])
    start = start_pose(np.random.default_rng([seed, index, cls, 0]), layout.poses[k, :2],
                       cell.camera(), cell.start_offset)
    return k, start


def sensor_rng(seed: int, index: int, name: str) -> np.random.Generator:
    """The generator of the sensor noise of the views of part ``name``'s run in scene ``index``
    (the same for every law, so that the laws' runs differ by the law alone)."""
    return np.random.default_rng([seed, index, part_index(name), 2])


@dataclass
class CellResult:
    """Every episode of :func:`run_cell`: ``episodes[law]`` lists them in (scene, target) order;
    ``strip`` is the one run kept with its frames (or ``None``)."""

    episodes: dict[str, list[Episode]]
    scenes: list[dict] = field(default_factory=list)
    strip: Episode | None = None


def run_cell(make_detector: DetectorFactory, cell: CellConfig = CellConfig(),
             servo: ServoConfig = ServoConfig(), laws: Sequence[str] = ("plain", "symmetric"),
             scenes: int | Sequence[int] = 20, seed: int = 0, gripper: Gripper = Gripper(),
             strip: tuple[int, str] | None = None, progress: bool = True) -> CellResult:
    """Servo every target of every scene with every law.

    :param make_detector: ``rng -> detector``; called once per run with a generator seeded by
        ``(seed, scene, target)`` (the same for both laws). Real detectors ignore the generator
        (build the model once, outside).
    :param scenes: how many scenes (``0 .. scenes - 1``), or the indices of the scenes to run
        (e.g. ``[4, 9]``: the scenes of earlier failures; each scene and run is seeded by its
        index, so scene 4 alone is the scene 4 of a 20-scene cell, run for run).
    :param strip: ``(scene, part name)`` of the run whose frames to keep (with the last law of
        ``laws``), for the image strip.
    """
    from dataclasses import replace

    from tqdm.auto import tqdm

    targets = cell.target_names()
    out = CellResult({law: [] for law in laws})
    indices = scene_indices(scenes)
    bar = tqdm(total=len(indices), desc="servo scenes", unit="scene", disable=not progress,
               dynamic_ncols=True)
    for s in indices:
        sim, family, bseed = scene_simulator(seed, s, cell)
        layout = sim.layout
        out.scenes.append({"scene": s, "background": family, "background_seed": bseed,
                           "parts": [PART_NAMES[i] for i in layout.parts],
                           "poses": layout.poses.tolist()})
        for name in targets:
            cls = part_index(name)
            k, start = run_start(seed, s, layout, name, cell)
            first: Episode | None = None
            for j, law in enumerate(laws):
                keep = strip is not None and strip == (s, name) and j == len(laws) - 1
                if first is not None and not keep and name not in servo.symmetric_parts:
                    # Both laws are the plain law for this part, from the same start with the
                    # same seeds: the run is the same, so it is not simulated twice.
                    out.episodes[law].append(replace(first, law=law))
                    continue
                sim.reset(start, sensor_rng(seed, s, name))
                detector = make_detector(np.random.default_rng([seed, s, cls, 1]))
                ep = run_episode(sim, detector, replace(servo, law=law), cls, k, gripper, keep)
                first = ep if first is None else first
                out.episodes[law].append(ep)
                if keep:
                    out.strip = ep
        bar.update(1)
    bar.close()
    return out


def scene_indices(scenes: int | Sequence[int]) -> list[int]:
    """``scenes`` as :func:`run_cell` takes it (a count or a list of indices) -> the indices, in
    order, each once; a negative index or count is an error."""
    if isinstance(scenes, (int, np.integer)):
        if scenes < 0:
            raise ValueError(f"scenes={scenes}: a count must be 0 or more")
        return list(range(int(scenes)))
    indices = [int(s) for s in scenes]
    if any(s < 0 for s in indices):
        raise ValueError(f"scenes={indices}: scene indices start at 0")
    return list(dict.fromkeys(indices))


def summarize(result: CellResult, symmetric_parts: Sequence[str] = ()) -> dict:
    """Per law: per-part and overall rates (``success``, ``right_heading``, ``converged``), mean
    and median steps of the converged runs, mean misses, run count. ``overall`` is the mean over
    the parts (each part has the same number of runs), the paper's figure."""
    table = {}
    for law, eps in result.episodes.items():
        parts = {}
        for name in dict.fromkeys(PART_NAMES[e.part] for e in eps):
            sel = [e for e in eps if PART_NAMES[e.part] == name]
            conv = [e.steps for e in sel if e.converged]
            parts[name] = {
                "runs": len(sel),
                "success": float(np.mean([e.success for e in sel])),
                "right_heading": float(np.mean([e.right_heading for e in sel])),
                "converged": float(np.mean([e.converged for e in sel])),
                "steps_mean": float(np.mean(conv)) if conv else None,
                "steps_median": float(np.median(conv)) if conv else None,
                "misses_mean": float(np.mean([e.misses for e in sel])),
                "symmetric_law": law == "symmetric" and name in symmetric_parts,
            }
        keys = ("success", "right_heading", "converged")
        overall = {k: float(np.mean([p[k] for p in parts.values()])) for k in keys}
        conv = [e.steps for e in eps if e.converged]
        overall["steps_mean"] = float(np.mean(conv)) if conv else None
        overall["runs"] = len(eps)
        table[law] = {"parts": parts, "overall": overall}
    return table


__all__ = ["CellConfig", "CellResult", "start_pose", "make_scene", "scene_simulator", "run_start",
           "sensor_rng", "run_cell", "scene_indices", "summarize"]
