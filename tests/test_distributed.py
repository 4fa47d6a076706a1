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
