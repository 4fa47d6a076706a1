"""Multi-process training through torch.distributed (torchrun, gloo on the CPU)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from toydata import make_toy_dataset  # noqa: E402

BIN = Path(sys.executable).parent


@pytest.mark.slow
def test_torchrun_two_processes_train_and_checkpoint(tmp_path):
    make_toy_dataset(tmp_path / "toy", scenes=3, frames=8)
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run(
        [str(BIN / "torchrun"), "--standalone", "--nproc-per-node", "2", "-m", "loop_core.cli",
         "train", f"dataset.root={tmp_path / 'toy'}", "detector=yolov3_tiny",
         "detector.input_size=128", "train=smoke", "train.batch_size=2", f"out={out}",
         "codec.angle_step=30", "progress=false", f"runs_dir={tmp_path / 'runs'}"],
        capture_output=True, text=True, timeout=900, env=env)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2]
    assert (out / "last.ckpt").is_file() and (out / "done.json").is_file()
    # 8 training frames (2 scenes of 8, every other one held out) split over 2 ranks at batch 2:
    # 2 steps per epoch, where one process alone would take 4
    assert history[0]["steps"] == 2


def _toy_train(tmp_path, *extra):
    make_toy_dataset(tmp_path / "toy", scenes=3, frames=8)
    out = tmp_path / "out"
    run = subprocess.run(
        [str(BIN / "loop"), "train", f"dataset.root={tmp_path / 'toy'}", "detector=yolov3_tiny",
         "detector.input_size=128", "train=smoke", "train.batch_size=2", f"out={out}",
         "codec.angle_step=30", "progress=false", f"runs_dir={tmp_path / 'runs'}", *extra],
        capture_output=True, text=True, timeout=900, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return run, out


def test_train_processes_split_each_batch_over_cpu_processes(tmp_path):
    """``train.processes=2``: two gloo ranks started by ``loop train`` itself (no torchrun), each
    loading half of every batch, so an epoch has the steps of one process at the same batch."""
    import torch

    run, out = _toy_train(tmp_path, "train.processes=2")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "training in 2 processes of" in run.stdout
    assert "2 processes (gloo)" in run.stdout
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2]
    # 8 training frames at batch 2: 4 steps per epoch, as one process takes (torchrun's ranks,
    # each at the whole batch size, would take 2)
    assert history[0]["steps"] == 4 and history[1]["steps"] == 8
    assert (out / "done.json").is_file()
    ckpt = torch.load(out / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["meta"]["trained_on"]["processes"] == 2
    # the parent writes the final state of rank 0
    done = json.loads((out / "done.json").read_text())
    assert done["epoch"] == 2 and done["step"] == 8


def test_train_processes_must_divide_the_batch():
    from loop_core.errors import ConfigError
    from loop_core.train import TrainConfig

    with pytest.raises(ConfigError, match="batch_size.*multiple of train.processes=3"):
        TrainConfig.from_mapping({"batch_size": 8, "processes": 3})
    with pytest.raises(ConfigError, match="processes"):
        TrainConfig.from_mapping({"processes": 0})
    assert TrainConfig.from_mapping({"batch_size": 8, "processes": 2}).processes == 2
