"""Where LOOP finds its configuration folder and writes its runs."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def conf_dir() -> Path:
    """The Hydra config folder: ``$LOOP_CONF`` if set, else ``conf/`` beside the package."""
    path = Path(os.environ.get("LOOP_CONF", REPO_ROOT / "conf")).resolve()
    if not (path / "config.yaml").is_file():
        raise FileNotFoundError(
            f"LOOP's config folder {path} has no config.yaml. Install LOOP from its source tree "
            f"(`make install`, editable) or point LOOP_CONF at a copy of its conf/ folder."
        )
    return path
