"""``loop synth``: generate a LOOP-like tabletop dataset, its LOOP^S variant, or stitched crops.

    loop synth                                  # conf/dataset/demo.yaml's recipe into data/demo
    loop synth dataset=paper out=data/paper     # the paper-sized dataset (15 x 477 frames)
    loop synth variant=stitched                 # LOOP^S of the demo dataset into data/demo_stitched
    loop synth variant=random source=data/mine n=300 backgrounds=[wood,clutter] out=data/mine_random

See docs/synth.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

HELP = "generate the synthetic tabletop dataset (variant=video|stitched|random), with contact sheets"

VARIANTS = ("video", "stitched", "random")


class UsageError(Exception):
    """A wrong option: printed as ``loop synth: <message>`` with exit status 2."""


def _params(cfg):
    from loop_core.config import to_container
    from loop_core.synth.presets import SynthParams

    node = cfg.dataset.get("synth")
    if node is None:
        raise UsageError(f"dataset {cfg.dataset.name!r} has no `synth:` recipe; pick a "
                         f"generated preset (dataset=demo or dataset=paper) or add one "
                         f"(see conf/dataset/demo.yaml)")
    try:
        return SynthParams.from_dict(to_container(node, resolve=True))
    except (TypeError, ValueError) as exc:
        raise UsageError(f"dataset.synth: {exc}") from None


def _source(cfg) -> Path:
    """The source dataset of the stitched variants (generated first when it is the preset's)."""
    from loop_core.synth.generate import generate

    if cfg.source is not None:
        src = Path(cfg.source)
        if not (src / "dataset.yaml").is_file():
            raise UsageError(f"source {src} has no dataset.yaml (a LOOP native dataset "
                             f"folder is expected)")
        return src
    src = Path(cfg.dataset.root)
    generate(_params(cfg), src, cfg.dataset.name, workers=int(cfg.workers),
             progress=bool(cfg.progress), contact_sheets=bool(cfg.contact_sheets),
             visibility_threshold=float(cfg.dataset.get("visibility_threshold", 0.5)))
    return src


def main(cfg) -> int:
    try:
        return _run(cfg)
    except (UsageError, FileExistsError) as exc:
        print(f"loop synth: {exc}", file=sys.stderr)
        return 2


def _run(cfg) -> int:
    from loop_core.data.formats.native import read_dataset

    variant = str(cfg.variant)
    if variant not in VARIANTS:
        raise UsageError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    threshold = float(cfg.dataset.get("visibility_threshold", 0.5))
    backgrounds = list(cfg.backgrounds) if cfg.backgrounds is not None else None
    if variant == "video":
        from loop_core.synth.generate import generate

        params = _params(cfg)
        out = Path(cfg.out if cfg.out is not None else cfg.dataset.root)
        ds = generate(params, out, cfg.dataset.name, overwrite=bool(cfg.overwrite),
                      workers=int(cfg.workers), progress=bool(cfg.progress),
                      contact_sheets=bool(cfg.contact_sheets), visibility_threshold=threshold)
    elif variant == "stitched":
        from loop_core.synth.stitch import stitch_variant

        src = _source(cfg)
        out = Path(cfg.out if cfg.out is not None else f"{src}_stitched")
        ds = stitch_variant(read_dataset(src), out, backgrounds=backgrounds, workers=int(cfg.workers),
                            template_frame=int(cfg.template_frame), seed=int(cfg.seed),
                            overwrite=bool(cfg.overwrite), progress=bool(cfg.progress),
                            contact_sheets=bool(cfg.contact_sheets), visibility_threshold=threshold)
    else:
        from loop_core.synth.stitch import stitch_dataset

        src = _source(cfg)
        out = Path(cfg.out if cfg.out is not None else f"{src}_random")
        source = read_dataset(src)
        firsts = {s.name: s.frames[min(int(cfg.template_frame), len(s) - 1)]
                  for s in source.scenes if s.frames}
        ds = stitch_dataset(source, firsts, backgrounds, int(cfg.n), out,
                            angle_step_deg=float(cfg.angle_step), seed=int(cfg.seed),
                            progress=bool(cfg.progress), contact_sheets=bool(cfg.contact_sheets))
        missing = ds.scenes[0].meta.get("uncovered_bins", 0)
        if missing:
            print(f"loop synth: {missing} (crop, angle bin) pairs were never shown; raise n=",
                  file=sys.stderr)
    frames = sum(len(s) for s in ds.scenes)
    print(f"loop synth: {len(ds.scenes)} scenes, {frames} frames in {out} "
          f"(splits: {', '.join(f'{k}={len(v)}' for k, v in ds.split().items())})")
    if cfg.contact_sheets:
        print(f"contact sheets: {out / 'contact_sheets'}")
    return 0
