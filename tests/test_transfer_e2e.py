"""Parts on a table the model never saw (issue 36): a model trained on the frames of one table
finds the parts on another, when its training moves the parts onto other tables
(``train.augment.background_prob`` with ``cut=mask`` and ``table_light``); trained on the one
table alone it finds far fewer. The fixture plugin's tiny FCOS, about a minute per model."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent / "fixture_plugin"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny  # noqa: E402
from toydata import CLASSES, fcos_tiny_setup, register_fcos_tiny, toy_frame  # noqa: E402

from loop_core.data.formats import native  # noqa: E402
from loop_core.data.model import Dataset, Scene  # noqa: E402
from loop_core.evaluation import evaluate  # noqa: E402
from loop_core.synth.backgrounds import make_background  # noqa: E402
from loop_core.train import TrainConfig, fit, predict_oriented, read_image  # noqa: E402

NAME = "fcos_tiny_transfer"
SIZE = (160, 120)
MOVED = {"background_prob": 0.6, "cut": "mask", "table_light": 0.5,
         "background_tables": ("photo", "clutter", "wood", "black")}


def table_scene(root: Path, name: str, table: str, frames: int, seed: int) -> Scene:
    """``frames`` frames of a plate and a tile (the toy parts, a heading notch each) on a pale
    plain table (``table="pale"``) or a generated wood table (``"wood"``)."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    out = []
    for i in range(frames):
        if table == "pale":
            image = np.clip(rng.normal(228, 4, (h, w, 3)), 0, 255).astype(np.uint8)
        else:
            image = make_background("wood", rng, (h, w), 1.0)
        out.append(toy_frame(root, name, i, image, rng, (45, 60), (115, 60), (8, 15)))
    return Scene(name, out, {"split": "train"})


@pytest.fixture(scope="module")
def two_tables(tmp_path_factory):
    root = tmp_path_factory.mktemp("tables")
    dataset = Dataset(CLASSES, [table_scene(root, "pale", "pale", 24, 0),
                                table_scene(root, "wood", "wood", 12, 1)], root, "two_tables")
    native.write_dataset(dataset)
    register_fcos_tiny(NAME)
    return dataset


def recall_on_the_other_table(dataset: Dataset, out: Path, augment: dict) -> float:
    """Train on the pale table's frames only; the recall at score 0.3 on the wood table's."""
    codec, wrapper, meta = fcos_tiny_setup(dataset, NAME, 30.0)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    cfg = TrainConfig(epochs=60, freeze_backbone_epochs=0, batch_size=4, val_fraction=0.2,
                      val_max_frames=4, augment=augment)
    fit(model, wrapper, dataset.subset(["pale"]), cfg, out, meta, seed=0, progress=False,
        log=lambda *_: None)
    frames = dataset.scene("wood").frames
    preds = predict_oriented(model, wrapper, [read_image(dataset.image_path(f)) for f in frames])
    result = evaluate([{"obb": f.obb, "cls": f.cls} for f in frames], preds, 2,
                      score_threshold=0.3)
    return float(result["groups"]["global"]["recall"])


@pytest.mark.slow
def test_a_model_trained_on_one_table_finds_the_parts_on_another(two_tables, tmp_path):
    moved = recall_on_the_other_table(two_tables, tmp_path / "moved", MOVED)
    alone = recall_on_the_other_table(two_tables, tmp_path / "alone", {})
    assert moved >= 0.8, f"recall on the unseen table {moved:.2f}"
    assert moved >= alone + 0.15, f"moved onto other tables {moved:.2f}, the one table {alone:.2f}"
