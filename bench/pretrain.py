"""Rebuild ``loop_yolov3``'s shipped starting point, ``weights/yolov3_tiny_synthetic.pt``:
``yolov3_tiny`` trained on LOOP's pretraining corpus (:mod:`loop_core.pretraining`:
procedural parts of eight families on every table kind, under a room's light), then its
class-free tensors exported (:mod:`loop_yolov3.init_weights`).

Three steps, each resumable: the corpus (frames already written are kept), the training
(``loop train ... resume=true``: a run that the clock cut, or a killed one, goes on from its last
whole epoch), the export. Run it again with the same arguments to go on; on a GPU, add
``--train train=gpu``-style overrides.

    make pretrained-weights                  # = python -m bench.pretrain
    python -m bench.pretrain --samples 200000 --minutes 600 --train train.batch_size=32
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_OUT = Path("plugins/yolov3/loop_yolov3/weights/yolov3_tiny_synthetic.pt")


def overrides(samples: int, minutes: float, extra=()) -> list[str]:
    """The ``loop train`` overrides of the pretraining (the CPU preset, as many epochs as make
    ``samples`` augmented samples, the cosine decay over those steps)."""
    return ["train=cpu", "train.epochs=auto", f"train.auto_images={int(samples)}",
            "train.auto_epochs=[2,400]", "train.schedule_on=steps",
            f"train.time_budget_min={float(minutes)}", "train.val_max_frames=60",
            "train.pose_check=false", "train.threshold=validation",
            "train.augment.paste_prob=0.5", "train.augment.background_prob=0.3",
            "train.augment.background_tables=[photo,clutter,homogeneous,black,wood]",
            "train.augment.cut=mask", "train.augment.table_light=0.7",
            "detector.init_weights=null", *extra]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.pretrain",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/pretrain", help="the corpus's folder")
    parser.add_argument("--frames", type=int, default=3000, help="frames in the corpus")
    parser.add_argument("--seed", type=int, default=0, help="the corpus's seed")
    parser.add_argument("--run", default="runs/pretrain", help="the training run's folder")
    parser.add_argument("--samples", type=int, default=36000,
                        help="augmented training samples in all (sets the epochs)")
    parser.add_argument("--minutes", type=float, default=90.0,
                        help="the training's safety cap per call (rerun to go on)")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="the weights file to write")
    parser.add_argument("--train", nargs="*", default=[], help="more `loop train` overrides")
    args = parser.parse_args(argv)

    from loop_core.errors import UserError
    from loop_core.pretraining import write_corpus
    import loop_core
    from loop_yolov3.init_weights import export

    write_corpus(args.data, frames=args.frames, seed=args.seed)
    run = Path(args.run)
    try:
        best = loop_core.train(args.data, run, detector="yolov3_tiny",
                               overrides=overrides(args.samples, args.minutes, args.train),
                               resume=(run / "last.ckpt").is_file())
    except UserError as exc:
        print(f"{exc}\nrerun `python -m bench.pretrain` with the same arguments to go on",
              file=sys.stderr)
        return 3
    history = json.loads((run / "history.json").read_text()) if (run / "history.json").is_file() else []
    maps = [e.get("val_mAP") for e in history if isinstance(e, dict) and e.get("val_mAP") is not None]
    meta = {"corpus": {"frames": args.frames, "seed": args.seed}, "samples": args.samples,
            "epochs": len(history), "val_mAP": max(maps) if maps else None}
    info = export(best, args.out, meta)
    size = Path(args.out).stat().st_size
    print(f"{args.out}: {size / 1e6:.2f} MB, {info}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
