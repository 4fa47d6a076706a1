"""``loop predict``: oriented predictions (native-format lines) and rendered images."""

from __future__ import annotations

HELP = "predict oriented boxes on images or a video with a trained model, and render them"


def frames_of(path):
    """``(name, BGR image)`` pairs of an image file, an image folder or a video."""
    from pathlib import Path

    import cv2

    from loop_core.labeling.video_io import IMAGE_EXTENSIONS, VideoSource, image_files

    path = Path(path)
    if path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise SystemExit(f"{path}: not a readable image")
        yield path.name, image
        return
    source = VideoSource.of(path)
    names = [p.name for p in image_files(path)] if source.is_folder else None
    for i, frame in enumerate(source.frames()):
        name = names[i] if names else f"{i:06d}.jpg"
        if frame is None:
            print(f"warning: frame {i} ({name}) of {path} is unreadable; skipped")
            continue
        yield name, frame


def main(cfg) -> int:
    import json
    from itertools import islice
    from pathlib import Path

    import cv2
    from tqdm.auto import tqdm

    from loop_core.draw import draw_obbs
    from loop_core.io import atomic_open, atomic_write_bytes
    from loop_core.methods import loop_predictor
    from loop_core.model_io import classes_of

    predictor, meta = loop_predictor(cfg.checkpoint, batch_size=int(cfg.batch_size))
    names = [c.name for c in classes_of(meta)]
    out = Path(cfg.out)
    stream = frames_of(cfg.images)
    count = 0
    with atomic_open(out / "predictions.jsonl", "w") as fh, tqdm(desc="predict", unit="img", disable=not cfg.progress) as bar:
        while chunk := list(islice(stream, int(cfg.batch_size))):
            for (name, image), pred in zip(chunk, predictor([im for _, im in chunk])):
                keep = pred["score"] >= cfg.score_threshold
                obb, cls, score = pred["obb"][keep], pred["cls"][keep], pred["score"][keep]
                fh.write(json.dumps({
                    "image": name, "width": image.shape[1], "height": image.shape[0],
                    "instances": [{"class": names[c], "obb": [float(v) for v in o],
                                   "score": round(float(s), 5)}
                                  for o, c, s in zip(obb, cls.tolist(), score)]}) + "\n")
                if cfg.render:
                    canvas = draw_obbs(image.copy(), obb, cls, names, score)
                    ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, 90])
                    atomic_write_bytes(out / "rendered" / f"{Path(name).stem}.jpg", buf.tobytes())
                count += 1
            bar.update(len(chunk))
    print(f"{count} images -> {out / 'predictions.jsonl'}" + (f", {out / 'rendered'}/" if cfg.render else ""))
    return 0
