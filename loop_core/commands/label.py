"""``loop label``: label every frame of a video (or of each video in a folder) from the hand-made
labels of its frame 0; writes a native dataset plus quality reports (see docs/labeling.md)."""

from __future__ import annotations

HELP = "label whole videos from one hand-labelled frame each (ORB motion, quality reports, resumable)"


def _num(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def run(cfg) -> dict:
    """Label as ``loop label`` does with the composed ``cfg``, holding ``out``'s lock; the
    result of :func:`loop_core.labeling.runner.label_all` (``loop label`` and
    ``loop_core.label(...)``, :mod:`loop_core.api`, both run this)."""
    from loop_core.config import to_container
    from loop_core.labeling.runner import label_all
    from loop_core.processes import out_lock

    options = to_container(cfg.propagate, resolve=True) if cfg.get("propagate") else {}
    classes = cfg.get("classes")
    if classes is not None and not isinstance(classes, str):
        classes = to_container(classes, resolve=True)
    with out_lock(cfg.out, "label"):  # one writer per dataset folder
        return label_all(cfg.video, cfg.first, cfg.out,
                         first_format=cfg.get("first_format"), classes=classes,
                         workers=cfg.get("workers"), options=options,
                         preview_every=int(cfg.preview_every),
                         jpeg_quality=int(cfg.jpeg_quality), progress=bool(cfg.progress),
                         force=bool(cfg.force), name=cfg.get("name"),
                         corrections=cfg.get("corrections"))


def main(cfg) -> int:
    import json

    from loop_core.data.errors import FormatError
    from loop_core.labeling.video_io import VideoError

    try:
        result = run(cfg)
    except (VideoError, FormatError, FileNotFoundError, ValueError, TypeError) as exc:
        print(f"loop label: {exc}")
        return 2
    # frames = labelled (frame 0, by hand) + accepted (propagated) + rejected; "kept" is the
    # share of the frames in the dataset (labelled + accepted)
    rows = [("video", "frames", "labelled", "accepted", "rejected", "kept", "refreshes",
             "median inliers", "median rms px", "seconds")]
    for s in result["videos"]:
        rows.append((s["name"], str(s["frames"]), str(s.get("labelled", 1)), str(s["accepted"]),
                     str(s["rejected"]), f"{100 * s['accepted_fraction']:.1f}%",
                     str(s["keyframe_refreshes"]),
                     _num(s["median_inliers"], ".0f"), _num(s["median_rms"], ".2f"),
                     _num(s["wall_seconds"], ".1f")))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    if result["skipped"]:
        print(f"skipped (already finished; force=true redoes them): {', '.join(result['skipped'])}")
    for video, c in result.get("corrections", {}).items():
        extra = (f"; {len(c['not_in_dataset'])} not in the dataset (frames it rejected)"
                 if c["not_in_dataset"] else "")
        print(f"corrections of {video} ({c['file']}): {len(c['corrected'])} frames replaced, "
              f"{c['unchanged']} unchanged{extra}")
    for w in result["warnings"]:
        print(f"WARNING {w}")
    print(f"dataset: {result['out']}  (summary: {result['out']}/labeling/summary.json)")
    if result["failed"]:
        print(json.dumps([{k: f[k] for k in ("name", "error")} for f in result["failed"]], indent=2))
        return 1
    return 0
