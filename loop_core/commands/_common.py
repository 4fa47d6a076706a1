"""Helpers shared by the command modules (not a command: the leading underscore keeps it out of
``loop --help``)."""

from __future__ import annotations

from pathlib import Path


def config_choice(group: str) -> str | None:
    """The option picked for a config group in this run (``detector=yolov3_tiny`` ->
    ``"yolov3_tiny"``), or ``None`` outside a Hydra run (e.g. a config made with ``compose``)."""
    from loop_core.config import run_choice

    return run_choice(group)


def detector_preset(cfg) -> str:
    """The detector preset a user picked (``conf/detector/<preset>.yaml`` or a plugin's own
    config): its name, not the plugin's (``yolov3_tiny``, not ``yolov3``)."""
    return config_choice("detector") or str(cfg.detector.name)


def require_dataset(cfg, command: str) -> Path:
    """``cfg.dataset.root`` when it holds a LOOP dataset; otherwise stop with a message that
    names the option (``dataset.root=``) and how each kind of dataset is made."""
    root = Path(str(cfg.dataset.root))
    if (root / "dataset.yaml").is_file():
        return root
    name = cfg.dataset.get("name", "?")
    why = "does not exist" if not root.exists() else "holds no dataset.yaml"
    raise SystemExit(
        f"dataset.root={root} {why} (the dataset `{name}` of conf/dataset/). "
        f"To {command} on your own labels, pass the folder `loop label` wrote: "
        f"`loop {command} dataset.root=data/mine ...`; the demo data are made by `loop synth` "
        "(or `make demo`).")
