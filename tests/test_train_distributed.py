"""Multi-process training through torch.distributed (torchrun, gloo on the CPU)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.procs import children, kill_all, wait_gone

from loop_core.kit.testing import make_toy_dataset

BIN = Path(sys.executable).parent


@pytest.mark.slow
def test_torchrun_two_processes_train_and_checkpoint(tmp_path):
    make_toy_dataset(tmp_path / "toy", scenes=3, frames=8, layout="pair", train_scenes=2)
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
    make_toy_dataset(tmp_path / "toy", scenes=3, frames=8, layout="pair", train_scenes=2)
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
    assert all("val_mAP" in h for h in history)  # both ranks validated, rank 0 scored
    assert (out / "done.json").is_file()
    ckpt = torch.load(out / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["meta"]["trained_on"]["processes"] == 2
    # the parent writes the final state of rank 0
    done = json.loads((out / "done.json").read_text())
    assert done["epoch"] == 2 and done["step"] == 8


@pytest.mark.slow  # ~30-40 s of `loop` processes: `make test-slow`
def test_train_processes_reproducible(tmp_path):
    """A fixed amount of work in two processes gives the same weights twice: each rank trains its
    own copy of the model (:func:`loop_core.train.own_copy`), not one shared copy that both
    optimizers would update, racing."""
    import torch

    weights = []
    for name in ("a", "b"):
        run, out = _toy_train(tmp_path / name, "train=cpu", "train.epochs=2",
                              "train.schedule_on=steps", "train.processes=2")
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
        weights.append(torch.load(out / "last.ckpt", map_location="cpu", weights_only=False)["model"])
    a, b = weights
    assert a.keys() == b.keys()
    assert [k for k in a if not torch.equal(a[k], b[k])] == []


def test_own_copy_shares_no_tensor():
    """A rank trains weights of its own: a model in shared memory (as ``torch.multiprocessing``
    hands it to a spawned rank) is copied out, and the copy's update leaves the original alone."""
    import torch

    from loop_core.train import own_copy

    model = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4)).share_memory()
    assert all(p.is_shared() for p in model.parameters())
    own = own_copy(model)
    assert not any(t.is_shared() for t in [*own.parameters(), *own.buffers()])
    with torch.no_grad():
        own[0].weight.add_(1.0)
        own[1].running_mean.add_(1.0)
    assert not torch.equal(own[0].weight, model[0].weight)
    assert float(model[1].running_mean.abs().max()) == 0.0


@pytest.mark.slow
def test_train_processes_resume_a_longer_schedule(tmp_path):
    run, out = _toy_train(tmp_path, "train.processes=2")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    # a longer schedule resumes from the last checkpoint in two processes again
    (out / "done.json").unlink()
    again, _ = _toy_train(tmp_path, "train.processes=2", "train.epochs=3", "resume=true")
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert "resumed from" in again.stdout and "after epoch 2" in again.stdout
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2, 3] and history[2]["steps"] == 12


def test_train_processes_must_divide_the_batch():
    from loop_core.errors import ConfigError
    from loop_core.train import TrainConfig

    with pytest.raises(ConfigError, match="batch_size.*multiple of train.processes=3"):
        TrainConfig.from_mapping({"batch_size": 8, "processes": 3})
    with pytest.raises(ConfigError, match="processes"):
        TrainConfig.from_mapping({"processes": 0})
    assert TrainConfig.from_mapping({"batch_size": 8, "processes": 2}).processes == 2


def _oracle(table):
    """A detector that knows each frame's parts (by the image's bytes), moves one of them off
    its part (the first in every third frame, else the second) and scores each detection by the
    frame's order plus its ``offset`` buffer: its mAP depends on the frames' order and on that
    buffer."""
    import torch

    class Oracle(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("offset", torch.zeros(1))

        def forward(self, images):
            out = []
            for image in images:
                boxes, labels, order = table[_image_key(image)]
                boxes = torch.as_tensor(boxes, dtype=torch.float32).clone()
                boxes[int(order % 3 != 0)] += 60.0  # one part missed: a false positive
                scores = 0.2 + 0.7 * ((order * 7919 % 97) / 97.0) + self.offset
                out.append({"boxes": boxes, "labels": torch.as_tensor(labels),
                            "scores": scores.expand(len(boxes)).clone()})
            return out

    return Oracle()


def _image_key(image) -> str:
    import hashlib

    return hashlib.blake2b((image * 255).round().byte().numpy().tobytes(), digest_size=8).hexdigest()


def _oracle_setup(root):
    from loop_core.data.formats.native import read_dataset
    from loop_core.inference import bgr_to_tensor, read_image
    from loop_core.model_io import make_codec, make_wrapper
    from loop_core.train import split_frames

    dataset = read_dataset(root)
    codec = make_codec(dataset.classes, {"angle_step": 30})
    wrapper = make_wrapper(dataset.classes, codec, {})
    _, val = split_frames(dataset, 0.5, 100)
    table = {}
    for order, (si, fi) in enumerate(val):
        frame = dataset.scenes[si].frames[fi].visible(0.5)
        boxes, labels = wrapper.encode_targets(frame.obb, frame.cls)
        table[_image_key(bgr_to_tensor(read_image(dataset.image_path(frame))))] = (boxes, labels, order)
    return dataset, wrapper, val, _oracle(table)


def _validate_rank(rank, world, port, root, out):
    import torch
    import torch.distributed as dist

    from loop_core.train import validate

    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    dataset, wrapper, val, model = _oracle_setup(root)
    if rank == 1:  # this rank's own running statistics: rank 0's must be used
        model.offset.fill_(5.0)
    result = validate(model, wrapper, dataset, val, 0.5, batch_size=3, rank=rank, world=world)
    if rank == 0:
        Path(out).write_text(json.dumps({"mAP": result["mAP"], "tp": result.get("tp")}))
    else:
        assert result is None
    dist.destroy_process_group()


def test_validation_split_over_ranks_scores_as_one_process(tmp_path):
    """Each rank predicts every other validation frame with rank 0's buffers, and rank 0 puts
    them back in order: the same mAP as one process predicting them all."""
    import torch.multiprocessing as mp

    from loop_core.train import _free_port, validate

    make_toy_dataset(tmp_path / "toy", scenes=3, frames=8, layout="pair", train_scenes=2)
    dataset, wrapper, val, model = _oracle_setup(tmp_path / "toy")
    assert len(val) >= 4
    alone = validate(model, wrapper, dataset, val, 0.5, batch_size=3)
    assert 0.0 < alone["mAP"] < 1.0  # the false positives and the scores' order matter
    out = tmp_path / "rank0.json"
    mp.start_processes(_validate_rank, args=(2, _free_port(), str(tmp_path / "toy"), str(out)),
                       nprocs=2, join=True, start_method="spawn")
    assert json.loads(out.read_text())["mAP"] == pytest.approx(alone["mAP"], abs=1e-12)


def _two_rank_train(tmp_path, out, epochs: int) -> list[str]:
    """``loop train`` of the toy data in ``tmp_path / "toy"`` in two processes, seconds a step."""
    return [str(BIN / "loop"), "train", f"dataset.root={tmp_path / 'toy'}", "detector=yolov3_tiny",
            "detector.input_size=128", "train=smoke", f"train.epochs={epochs}",
            "train.batch_size=2", "train.processes=2", f"out={out}", "codec.angle_step=30",
            "progress=false", f"runs_dir={tmp_path / 'runs'}"]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
def test_train_ranks_die_with_a_killed_parent(tmp_path):
    """``loop train train.processes=2`` killed by ``kill -9``: its ranks end with it (issue 38,
    item 2; they went on writing ``last.ckpt`` and ``history.json``, two writers beside a
    rerun). Started as a shell's ``loop train ... &`` starts it, with SIGINT ignored: torch's
    own guard (``PR_SET_PDEATHSIG`` with SIGINT) does nothing then."""
    import signal
    import time

    make_toy_dataset(tmp_path / "toy", scenes=3, frames=8, layout="pair", train_scenes=2)
    out = tmp_path / "out"
    parent = subprocess.Popen(
        _two_rank_train(tmp_path, out, epochs=500),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    kids: list[int] = []
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and parent.poll() is None:
            kids = children(parent.pid)  # the two ranks (and multiprocessing's resource tracker)
            if len(kids) >= 2 and (out / "history.json").is_file():  # the ranks are training
                break
            time.sleep(0.2)
        assert parent.poll() is None and (out / "history.json").is_file(), kids
        kids = children(parent.pid)
        assert len(kids) >= 2, kids
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        left = wait_gone(kids, 5)
        assert not left, f"training ranks outlived their killed parent: {left}"
        history = (out / "history.json").read_bytes()
        time.sleep(2)
        assert (out / "history.json").read_bytes() == history  # nobody writes the folder now
        assert not (out / "done.json").exists()
    finally:
        if parent.poll() is None:
            parent.kill()
        kill_all(kids)


def _limited_train(tmp_path, limit: int) -> tuple[subprocess.CompletedProcess, Path, str]:
    import resource

    make_toy_dataset(tmp_path / "toy", scenes=3, frames=8, layout="pair", train_scenes=2)
    out = tmp_path / "out"
    run = subprocess.run(
        _two_rank_train(tmp_path, out, epochs=1),
        capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    said = run.stdout + run.stderr
    assert run.returncode == 2, said[-3000:]
    assert "Traceback" not in said, said[-3000:]
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("loop train: ")]
    assert len(lines) == 1, said[-3000:]
    return run, out, lines[0]


@pytest.mark.slow
def test_a_ranks_full_disk_is_one_line_of_loop_train(tmp_path):
    """A full disk (``ulimit -f``) while rank 0 writes a checkpoint: ``loop train`` prints the
    rank's error as one line naming the file, exit status 2 (it was the ranks' traceback).
    Slow: a whole epoch before the first checkpoint."""
    # the model's largest tensor (shared with the ranks) fits, the first checkpoint does not
    _, out, line = _limited_train(tmp_path, 6_000_000)
    assert line.startswith(f"loop train: {out}") and "no room to write it" in line


def test_no_room_to_share_the_model_with_the_ranks_is_one_line(tmp_path):
    """The model goes to the ranks through shared memory (files in /dev/shm): no room there is
    one line saying so and what to do."""
    _, _, line = _limited_train(tmp_path, 1_000_000)
    assert "train.processes=2: the model cannot be shared with the ranks" in line
    assert "train.processes=1" in line
