"""Device, data-loading workers, mixed precision and distributed set-up (issue 16, docs/gpu.md).

The tests marked ``cuda`` run where PyTorch sees a CUDA device (bench/device_check.sh runs this
file on a GPU machine) and skip cleanly elsewhere; the rest run on the CPU everywhere.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from tests import FIXTURE_PLUGIN

sys.path.insert(0, str(FIXTURE_PLUGIN))

from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny  # noqa: E402
from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny  # noqa: E402

from loop_core import device as devices  # noqa: E402
from loop_core.augment import AugmentConfig  # noqa: E402
from loop_core.errors import ConfigError  # noqa: E402
from loop_core.model_io import load_model, make_meta, read_checkpoint  # noqa: E402
from loop_core.train import (DetectionSamples, EpochShuffle, TrainConfig, fit, make_loader,  # noqa: E402
                             predict_oriented, read_image, split_frames, training_device)

NAME = "fcos_tiny_device"
HAS_CUDA = torch.cuda.is_available()
cuda = pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device (bench/device_check.sh)")
no_cuda = pytest.mark.skipif(HAS_CUDA, reason="checks the behaviour without a CUDA device")

TRAINING_TOY = {"frames": 8}


@pytest.fixture(scope="module", autouse=True)
def registered():
    register_fcos_tiny(NAME)


@pytest.fixture(autouse=True)
def default_device():
    devices.set_default(None)
    yield
    devices.set_default(None)


def _setup(toy, step=30.0):
    return fcos_tiny_setup(toy, NAME, step)


def _train(toy, out, epochs, resume=False, device="cpu", **options):
    codec, wrapper, meta = _setup(toy)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    cfg = TrainConfig(epochs=epochs, freeze_backbone_epochs=1, batch_size=2, val_fraction=0.5,
                      val_max_frames=2, augment={"paste_prob": 0.5}, **options)
    state = fit(model, wrapper, toy.subset(["toy_00"]), cfg, out, meta, seed=0, resume=resume,
                progress=False, log=lambda *_: None, device=device)
    return model, state


def _same_weights(a, b) -> bool:
    return all(torch.equal(x.cpu(), y.cpu()) for x, y in zip(a.state_dict().values(),
                                                           b.state_dict().values()))


# -- device selection -------------------------------------------------------------------------

@pytest.mark.parametrize("spec,want", [(None, "auto"), ("auto", "auto"), ("CPU", "cpu"),
                                       (" cuda ", "cuda"), ("cuda:1", "cuda:1")])
def test_device_specs_are_normalised(spec, want):
    assert devices.parse(spec) == want


@pytest.mark.parametrize("spec", ["gpu", "cuda:", "cpu:0", "cuda:x", "mps", ""])
def test_a_wrong_device_is_an_error_that_names_the_choices(spec):
    with pytest.raises(ConfigError, match="auto, cpu, cuda or cuda:N"):
        devices.parse(spec)


def test_cpu_is_always_there():
    assert devices.resolve("cpu") == torch.device("cpu")
    assert "cpu" in devices.describe(torch.device("cpu"))


def test_auto_takes_cuda_when_there_is_one():
    want = "cuda" if HAS_CUDA else "cpu"
    assert devices.resolve("auto").type == want
    assert devices.resolve().type == "cpu"  # this suite's default (conftest: LOOP_DEVICE=cpu)


@no_cuda
def test_cuda_without_a_gpu_is_an_error_not_a_fallback():
    with pytest.raises(ConfigError, match="device=cpu or device=auto"):
        devices.resolve("cuda")
    with pytest.raises(ConfigError):
        devices.resolve("cuda:0")


def test_the_process_default_and_the_environment(monkeypatch):
    monkeypatch.setenv(devices.DEVICE_ENV, "cpu")
    assert devices.default_spec() == "cpu"
    devices.set_default("cuda:0")  # a `device=` option wins over the environment
    assert devices.default_spec() == "cuda:0"
    devices.set_default(None)
    assert devices.default_spec() == "cpu"
    monkeypatch.setenv(devices.DEVICE_ENV, "tpu")
    with pytest.raises(ConfigError):
        devices.default_spec()


def test_the_loop_cli_refuses_a_wrong_device(compose):
    """`loop <command> device=...` reaches set_default; a wrong value stops with the choices."""
    from loop_core.cli import COMMON_OPTIONS

    assert "device" in COMMON_OPTIONS
    cfg = compose("train", ["device=cpu"])
    assert devices.set_default(cfg.device) == "cpu"
    cfg = compose("predict", ["device=gpu", "checkpoint=x", "images=y", "out=z"])
    with pytest.raises(ConfigError, match="cuda:N"):
        devices.set_default(cfg.device)


def test_workers_pinning_and_precision_resolve_for_the_device(monkeypatch):
    cpu, gpu = torch.device("cpu"), torch.device("cuda", 0)
    monkeypatch.setattr(devices, "cpu_count", lambda: 16)
    assert devices.resolve_num_workers("auto", cpu) == 0      # the CPU path: no worker
    assert devices.resolve_num_workers("auto", gpu) == 8
    assert devices.resolve_num_workers("auto", gpu, processes=4) == 3
    monkeypatch.setattr(devices, "cpu_count", lambda: 2)
    assert devices.resolve_num_workers("auto", gpu) == 1
    assert devices.resolve_num_workers(3, cpu) == 3
    assert devices.resolve_pin_memory("auto", cpu) is False
    assert devices.resolve_pin_memory("auto", gpu) is True
    assert devices.resolve_amp("auto", cpu) == "off"
    assert devices.resolve_amp("off", cpu) == "off"
    for mode in ("bf16", "fp16"):
        with pytest.raises(ConfigError, match="needs a CUDA device"):
            devices.resolve_amp(mode, cpu)
    with pytest.raises(ConfigError, match="train.amp"):
        devices.resolve_amp("fp8", cpu)


@pytest.mark.parametrize("key,value", [("num_workers", -1), ("num_workers", "many"),
                                       ("pin_memory", "yes"), ("amp", "half"),
                                       ("persistent_workers", "auto")])
def test_train_options_are_checked(key, value):
    with pytest.raises(ConfigError, match=f"train.{key}"):
        TrainConfig.from_mapping({key: value})


def test_defaults_keep_the_cpu_path():
    cfg = TrainConfig()
    assert (cfg.num_workers, cfg.pin_memory, cfg.amp) == ("auto", "auto", "auto")
    assert devices.resolve_num_workers(cfg.num_workers, torch.device("cpu")) == 0


def test_torchrun_puts_each_rank_on_its_local_gpu(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert training_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match="CUDA_VISIBLE_DEVICES"):
        training_device("cuda:1")  # every rank would take the same card
    if not HAS_CUDA:
        assert training_device("auto") == torch.device("cpu")
        with pytest.raises(ConfigError):
            training_device("cuda")
    elif torch.cuda.device_count() < 2:
        with pytest.raises(ConfigError, match="LOCAL_RANK=1"):
            training_device("cuda")


def test_the_backend_follows_the_device(monkeypatch):
    """nccl for a CUDA rank, gloo for a CPU one (before: nccl whenever CUDA existed)."""
    import torch.distributed as dist

    from loop_core.train import distributed_setup

    seen = []
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setattr(dist, "is_initialized", lambda: False)
    monkeypatch.setattr(dist, "init_process_group", lambda backend: seen.append(backend))
    monkeypatch.setattr(dist, "get_rank", lambda: 1)
    assert distributed_setup(torch.device("cpu")) == (1, 2)
    assert distributed_setup(torch.device("cuda", 0)) == (1, 2)
    assert seen == ["gloo", "nccl"]


# -- data loading ---------------------------------------------------------------------------

def test_the_epoch_order_is_the_one_of_earlier_runs():
    """The CPU path keeps its batches: the order of the loader every run had before workers
    (shuffle=True, reseeded per epoch, iterated through tqdm.auto)."""
    from tqdm.auto import tqdm

    sampler = EpochShuffle(16, 0)
    assert list(sampler) == [3, 10, 15, 2, 5, 13, 7, 9, 12, 14, 6, 8, 11, 4, 1, 0]
    generator = torch.Generator()
    legacy = torch.utils.data.DataLoader(list(range(16)), batch_size=2, shuffle=True,
                                         generator=generator, collate_fn=lambda b: b)
    for seed, epoch in ((0, 0), (0, 3), (7, 1)):
        generator.manual_seed(seed * 1000 + epoch)
        sampler = EpochShuffle(16, seed)
        sampler.set_epoch(epoch)
        assert list(sampler) == [i for batch in tqdm(legacy, disable=True) for i in batch]


def test_scene_balance_is_used_by_the_loader_only_for_several_scenes(toy):
    """``make_loader`` draws balanced epochs with ``scene_balance`` when the training frames
    come from several scenes; with one scene (or the option off) every frame once."""
    from loop_core.train import BalancedShuffle

    items = [(si, fi) for si, scene in enumerate(toy.scenes)
             for fi in range(len(scene.frames))]
    assert len({si for si, _ in items}) > 1
    for balance, scenes, kind in ((True, None, BalancedShuffle), (False, None, EpochShuffle),
                                  (True, 0, EpochShuffle)):
        chosen = [it for it in items if scenes is None or it[0] == scenes]
        samples = DetectionSamples(toy, chosen, None, None, 0, 0.5)
        loader, _, _ = make_loader(samples, TrainConfig(scene_balance=balance, num_workers=0),
                                   0, torch.device("cpu"))
        assert type(loader.sampler.base) is kind
        assert len(list(loader.sampler)) == len(chosen)


def _batches(toy, workers, epochs=2, persistent=True):
    _, wrapper, _ = _setup(toy)
    train_items, _ = split_frames(toy, 0.25, 4)
    samples = DetectionSamples(toy, train_items, wrapper, AugmentConfig(paste_prob=0.5), 5, 0.5)
    cfg = TrainConfig(batch_size=3, num_workers=workers, persistent_workers=persistent)
    loader, n, pinned = make_loader(samples, cfg, 5, torch.device("cpu"))
    assert n == workers and pinned is False
    out = []
    for epoch in range(epochs):
        samples.set_epoch(epoch)
        loader.sampler.set_epoch(epoch)
        out.append([(images, targets) for images, targets in loader])
    return out


def _assert_same_batches(a, b):
    assert len(a) == len(b)
    for epoch_a, epoch_b in zip(a, b):
        assert len(epoch_a) == len(epoch_b)
        for (ia, ta), (ib, tb) in zip(epoch_a, epoch_b):
            assert all(torch.equal(x, y) for x, y in zip(ia, ib))
            assert all(torch.equal(x["boxes"], y["boxes"]) and torch.equal(x["labels"], y["labels"])
                       for x, y in zip(ta, tb))


def test_same_seed_same_batches_with_0_and_2_workers(training_toy):
    zero = _batches(training_toy, 0)
    _assert_same_batches(zero, _batches(training_toy, 2))
    _assert_same_batches(zero, _batches(training_toy, 2, persistent=False))
    # and the epochs differ from each other (augmentation and order follow the epoch)
    assert not all(torch.equal(x, y) for x, y in zip(zero[0][0][0], zero[1][0][0]))


WORKER_AFTER_OPENCV = """
import cv2, numpy as np, torch
from loop_core.augment import AugmentConfig
from loop_core.data.formats.native import read_dataset
from loop_core.codec import AngleCodec
from loop_core.train import DetectionSamples, TrainConfig, make_loader, split_frames
from loop_core.wrapper import LoopWrapper

if __name__ == "__main__":
    cv2.setNumThreads(2)  # this process runs parallel OpenCV first, as loop train does
    cv2.GaussianBlur(np.zeros((1500, 1500), np.float32), (0, 0), 3.0)
    toy = read_dataset({root!r})
    wrapper = LoopWrapper(AngleCodec(toy.num_classes, step_deg=30.0, symmetry=toy.symmetry),
                          toy.ratios, {{"score_threshold": 0.0}})
    items, _ = split_frames(toy, 0.25, 4)
    samples = DetectionSamples(toy, items, wrapper, AugmentConfig(), 5, 0.5)
    loader, n, _ = make_loader(samples, TrainConfig(batch_size=2, num_workers=1), 5,
                               torch.device("cpu"))
    loader.sampler.set_epoch(0)
    print("batches", n, sum(1 for _ in loader))
"""


def test_a_worker_starts_after_this_process_ran_parallel_opencv(training_toy, tmp_path):
    """A forked worker inherits OpenCV's thread pool without its threads and waits for them for
    ever at its first OpenCV call (``loop train`` hung so with ``train.num_workers=1``, the pose
    templates having been learnt with parallel OpenCV before): workers are spawned."""
    import subprocess
    import sys

    script = tmp_path / "worker_after_opencv.py"
    script.write_text(WORKER_AFTER_OPENCV.format(root=str(training_toy.root)))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[:2] == ["batches", "1"] and int(done.stdout.split()[2]) > 0


def test_resume_with_workers_continues_exactly_as_without(training_toy, tmp_path):
    """Killed after epoch 1 and resumed, with 2 workers: the weights of one uninterrupted run
    with none (workers change neither the batches nor a resume)."""
    full, _ = _train(training_toy, tmp_path / "full", epochs=2, num_workers=0)
    _train(training_toy, tmp_path / "killed", epochs=1, num_workers=2)  # "killed" after epoch 1
    resumed, state = _train(training_toy, tmp_path / "killed", epochs=2, resume=True,
                            num_workers=2)
    assert state.epoch == 2 and _same_weights(full, resumed)


def test_a_non_finite_loss_names_its_step(training_toy, tmp_path):
    class Diverged(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(()))

        def forward(self, images, targets=None):
            return {"loss_a": self.w * 1.0, "loss_b": self.w * float("nan")}

    _, wrapper, meta = _setup(training_toy)
    cfg = TrainConfig(epochs=1, batch_size=2, val_fraction=0)
    with pytest.raises(FloatingPointError, match=r"epoch 1, step 0.*loss_b"):
        fit(Diverged(), wrapper, training_toy.subset(["toy_00"]), cfg, tmp_path, meta,
            progress=False, log=lambda *_: None, device="cpu")


# -- checkpoints ------------------------------------------------------------------------------

def test_a_checkpoint_trained_on_cuda_loads_on_the_cpu(training_toy, tmp_path):
    """What a GPU run writes (CPU tensors, cuda metadata, the CUDA generator's state, an fp16
    scaler's state) loads for prediction and resumes on a machine without CUDA."""
    model, _ = _train(training_toy, tmp_path, epochs=1)
    trained_on = read_checkpoint(tmp_path / "last.ckpt")["meta"]["trained_on"]
    assert trained_on["device"] == "cpu" and trained_on["amp"] == "off"
    assert trained_on["processes"] == 1 and trained_on["num_workers"] == 0
    for name in ("last.ckpt", "best.ckpt"):
        ckpt = torch.load(tmp_path / name, map_location="cpu", weights_only=True)
        ckpt["meta"]["trained_on"] = {"device": "cuda:0", "name": "NVIDIA H100 80GB HBM3",
                                      "cuda": "13.0", "torch": "2.11.0+cu130", "amp": "bf16",
                                      "processes": 1, "num_workers": 8}
        ckpt["cuda_rng"] = torch.zeros(16, dtype=torch.uint8)
        ckpt["scaler"] = {"scale": 65536.0, "growth_factor": 2.0, "backoff_factor": 0.5,
                          "growth_interval": 2000, "_growth_tracker": 0}
        torch.save(ckpt, tmp_path / name)
    loaded, wrapper, meta = load_model(tmp_path / "best.ckpt", device="auto" if not HAS_CUDA
                                       else "cpu")
    assert meta["trained_on"]["device"] == "cuda:0"
    assert devices.model_device(loaded) == torch.device("cpu")
    image = read_image(training_toy.image_path(training_toy.scene("toy_01").frames[0]))
    a, b = (predict_oriented(m, wrapper, [image])[0] for m in (model, loaded))
    assert np.allclose(a["obb"], b["obb"])
    _, state = _train(training_toy, tmp_path, epochs=2, resume=True)  # on the CPU
    assert state.epoch == 2


# -- on a GPU ---------------------------------------------------------------------------------

@cuda
@pytest.mark.parametrize("amp", ["auto", "fp16", "off"])
def test_training_on_cuda(training_toy, tmp_path, amp):
    model, state = _train(training_toy, tmp_path, epochs=2, device="cuda", amp=amp)
    assert devices.model_device(model).type == "cuda"
    assert state.epoch == 2
    assert all(np.isfinite(v) for h in state.history for v in h["losses"].values())
    assert all(h["gpu_mem_mib"] > 0 for h in state.history)
    ckpt = torch.load(tmp_path / "last.ckpt", weights_only=True)  # no map_location: as written
    assert all(t.device.type == "cpu" for t in ckpt["model"].values())
    assert "cuda_rng" in ckpt and ("scaler" in ckpt) == (amp == "fp16")
    trained_on = ckpt["meta"]["trained_on"]
    assert trained_on["device"].startswith("cuda") and trained_on["num_workers"] >= 1
    assert trained_on["amp"] == devices.resolve_amp(amp, torch.device("cuda"))
    cpu_model, wrapper, _ = load_model(tmp_path / "last.ckpt", device="cpu")
    gpu_model, _, _ = load_model(tmp_path / "last.ckpt", device="cuda")
    image = read_image(training_toy.image_path(training_toy.scene("toy_01").frames[0]))
    a, b = (predict_oriented(m, wrapper, [image])[0] for m in (cpu_model, gpu_model))
    assert len(a["obb"]) == len(b["obb"])
    assert np.allclose(a["obb"], b["obb"], atol=1e-2)


@cuda
def test_resume_on_cuda(training_toy, tmp_path):
    _train(training_toy, tmp_path, epochs=1, device="cuda")
    _, state = _train(training_toy, tmp_path, epochs=2, device="cuda", resume=True)
    assert state.epoch == 2 and [h["epoch"] for h in state.history] == [1, 2]


@cuda
def test_yolov3_trains_under_mixed_precision(training_toy, tmp_path):
    """The default detector's own loss (float32 inside autocast) on the GPU, one short run."""
    from loop_core.model_io import build_detector, training_boxes_wh

    codec, wrapper, _ = _setup(training_toy)
    detector = {"name": "yolov3", "variant": "tiny", "width_multiple": 0.25, "strides": [8, 16],
                "input_size": 128, "class_head": "shared", "class_groups": "loop"}
    model = build_detector(detector, codec)
    cfg = TrainConfig(epochs=1, batch_size=2, val_fraction=0.5, val_max_frames=2, amp="auto")
    model.prepare(training_boxes_wh(training_toy, wrapper, cfg.visibility_threshold))
    meta = make_meta(detector, codec, training_toy.classes, wrapper)
    state = fit(model, wrapper, training_toy.subset(["toy_00"]), cfg, tmp_path, meta,
                progress=False, log=lambda *_: None, device="cuda")
    assert all(np.isfinite(v) for v in state.history[0]["losses"].values())
