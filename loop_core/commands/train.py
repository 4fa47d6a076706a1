"""``loop train``: train a LOOP model on a labelled dataset (checkpoints in ``out``)."""

from __future__ import annotations

HELP = "train a LOOP model (any detector plugin x angle codec) on a labelled dataset"


def default_out(cfg, preset: str) -> str:
    """``runs/models/<detector preset>_<angle step>``, e.g. ``runs/models/yolov3_tiny_10``."""
    return f"runs/models/{preset}_{float(cfg.codec.angle_step):g}"


def main(cfg) -> int:
    return run(cfg)[0]


def run(cfg, preset: str | None = None) -> tuple[int, str]:
    """Train as ``loop train`` does with the composed ``cfg``; ``(exit status, out folder)``
    (status 1: the safety cap stopped the run). ``loop train`` and ``loop_core.train(...)``
    (:mod:`loop_core.api`) both run this.

    :param preset: the detector preset's name (default: the one this Hydra run chose,
        :func:`~loop_core.commands._common.detector_preset`).
    """
    import contextlib
    import os

    from loop_core.commands._common import detector_preset, require_dataset
    from loop_core.data.formats.native import read_dataset
    from loop_core.processes import out_lock
    from loop_core.train import train_model

    root = require_dataset(cfg, "train")
    dataset = read_dataset(root)
    names = list(cfg.scenes) if cfg.scenes else dataset.split().get("train", [])
    if not names:
        raise SystemExit(f"no training scenes in {root} (no scene has split 'train'); "
                         f"pass scenes=[...]")
    preset = preset or detector_preset(cfg)
    out = cfg.out if cfg.out is not None else default_out(cfg, preset)
    # one run at a time in a folder; under torchrun rank 0 holds it for all the ranks
    first = int(os.environ.get("RANK", "0")) == 0
    lock = out_lock(out, "train") if first else contextlib.nullcontext()
    with lock:
        state = train_model(dataset.subset(names), cfg.detector, cfg.codec, cfg.wrapper,
                            cfg.train, out, seed=int(cfg.seed), resume=bool(cfg.resume),
                            progress=bool(cfg.progress), preset=preset)
    best = max((h.get("val_mAP", -1) for h in state.history), default=-1)
    summary = (f"{state.epoch} epochs, {state.elapsed_s / 60:.1f} min"
               + (f", best val mAP {best:.3f}" if best >= 0 else "") + f"; checkpoints in {out}")
    if state.capped:  # a fixed amount of work cut by its safety cap (the warning above says how)
        print(f"not done: the safety cap stopped it after {summary}; rerun with a larger "
              f"train.time_budget_min and resume=true to finish it")
        return 1, str(out)
    print(f"done: {summary}")
    warn_if_weak(out)
    return 0, str(out)


def warn_if_weak(out) -> None:
    """Print :func:`loop_core.model_health.warning` for the run's ``best.ckpt`` in ``out``
    (nothing when the model is not weak, or there is no checkpoint)."""
    from pathlib import Path

    from loop_core.model_health import warning
    from loop_core.model_io import read_checkpoint
    from loop_core.train import CHECKPOINT_BEST

    best = Path(out) / CHECKPOINT_BEST

    if best.is_file():
        ckpt = read_checkpoint(best, keys=("meta", "state"))
        epochs_done = (ckpt.get("state") or {}).get("epoch")  # the best epoch's ...
        done = Path(out) / "done.json"
        if done.is_file():  # ... or, for a finished run, every epoch it planned
            import json

            try:
                epochs_done = json.loads(done.read_text()).get("epoch", epochs_done)
            except (OSError, ValueError, AttributeError):
                pass
        text = warning(ckpt["meta"], epochs_done)
        if text:
            print(text)
