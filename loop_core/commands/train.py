"""``loop train``: train a LOOP model on a labelled dataset (checkpoints in ``out``)."""

from __future__ import annotations

HELP = "train a LOOP model (any detector plugin x angle codec) on a labelled dataset"


def main(cfg) -> int:
    from loop_core.data.formats.native import read_dataset
    from loop_core.train import train_model

    dataset = read_dataset(cfg.dataset.root)
    names = list(cfg.scenes) if cfg.scenes else dataset.split().get("train", [])
    if not names:
        raise SystemExit(f"no training scenes in {cfg.dataset.root} (no scene has split 'train'); "
                         f"pass scenes=[...]")
    state = train_model(dataset.subset(names), cfg.detector, cfg.codec, cfg.wrapper, cfg.train,
                        cfg.out, seed=int(cfg.seed), resume=bool(cfg.resume),
                        progress=bool(cfg.progress))
    best = max((h.get("val_mAP", -1) for h in state.history), default=-1)
    print(f"done: {state.epoch} epochs, {state.elapsed_s / 60:.1f} min"
          + (f", best val mAP {best:.3f}" if best >= 0 else "") + f"; checkpoints in {cfg.out}")
    return 0
