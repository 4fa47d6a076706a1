"""Where LOOP computes: the ``device`` option, the training data loader's workers, mixed precision.

``device`` (an option of every command, ``conf/config.yaml``; also the environment variable
``LOOP_DEVICE`` for code that runs outside a ``loop`` command, e.g. the benchmarks):

* ``auto`` (default): the current CUDA device when PyTorch sees one, else the CPU;
* ``cpu``; ``cuda`` (the current CUDA device); ``cuda:N`` (the N-th).

Asking for CUDA where there is none is an error that names the fix (never a silent fallback).
Under ``torchrun`` every rank takes ``cuda:$LOCAL_RANK`` (see :func:`loop_core.train.distributed_setup`).

Workers (``train.num_workers``): ``auto`` is 0 on the CPU, where a worker would take a core from
the training process itself (the demo's figures and time on a 2-core machine are those of 0
workers), and ``min(8, CPUs / processes)`` when the model trains on a GPU, which the training
process alone cannot feed. Precision (``train.amp``): ``auto`` is bf16 autocast on a CUDA device
that supports it, else fp16 with a gradient scaler, and full float32 on the CPU.
"""

from __future__ import annotations

import contextlib
import os
import re

import torch

from loop_core.errors import ConfigError

#: The environment variable that sets the default device (a ``device=`` option overrides it).
DEVICE_ENV = "LOOP_DEVICE"
#: ``train.amp`` values.
AMP_MODES = ("auto", "off", "bf16", "fp16")
#: most DataLoader workers ``num_workers: auto`` gives one training process
MAX_AUTO_WORKERS = 8

_SPEC = re.compile(r"^(auto|cpu|cuda)(?::(\d+))?$")
_default: str | None = None


def parse(spec) -> str:
    """``spec`` normalised (``"auto"``, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``); a
    :class:`~loop_core.errors.ConfigError` for anything else."""
    text = "auto" if spec is None else str(spec).strip().lower()
    match = _SPEC.match(text)
    if not match or (match.group(2) is not None and match.group(1) != "cuda"):
        raise ConfigError(f"device={spec!r}: expected auto, cpu, cuda or cuda:N (e.g. cuda:0)")
    return text


def set_default(spec) -> str:
    """Make ``spec`` the device of this process (every ``loop`` command calls this with its
    ``device`` option); returns it normalised. ``None`` goes back to ``$LOOP_DEVICE``/auto."""
    global _default
    _default = None if spec is None else parse(spec)
    return default_spec()


def default_spec() -> str:
    """The device this process uses when a function is given none."""
    return _default if _default is not None else parse(os.environ.get(DEVICE_ENV) or "auto")


def resolve(spec=None) -> torch.device:
    """The :class:`torch.device` of ``spec`` (``None``: :func:`default_spec`), checked.

    :raises ConfigError: CUDA asked for where PyTorch sees none, or an index out of range.
    """
    text = default_spec() if spec is None else parse(spec)
    if text == "auto":
        if not torch.cuda.is_available():
            return torch.device("cpu")
        return torch.device("cuda", torch.cuda.current_device())
    if text == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        why = ("this PyTorch is built without CUDA" if torch.version.cuda is None
               else "PyTorch sees no CUDA device here")
        raise ConfigError(f"device={text}: {why} (torch {torch.__version__}); use device=cpu "
                          f"or device=auto")
    index = torch.cuda.current_device() if text == "cuda" else int(text.split(":")[1])
    count = torch.cuda.device_count()
    if index >= count:
        raise ConfigError(f"device={text}: this machine has {count} CUDA device(s), "
                          f"cuda:0..cuda:{count - 1}")
    return torch.device("cuda", index)


def describe(device: torch.device) -> str:
    """One line for the log: ``cuda:0 (NVIDIA H100 80GB HBM3, 79.1 GiB; torch 2.11.0+cu130)``."""
    device = torch.device(device)
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        return (f"{device} ({props.name}, {props.total_memory / 2**30:.1f} GiB; "
                f"torch {torch.__version__})")
    return f"{device} ({torch.get_num_threads()} threads; torch {torch.__version__})"


def info(device: torch.device) -> dict:
    """What a checkpoint records of the device that trained it (``meta["trained_on"]``)."""
    device = torch.device(device)
    out = {"device": str(device), "torch": str(torch.__version__)}  # (TorchVersion is no str to unpickle)
    if device.type == "cuda":
        out["name"] = torch.cuda.get_device_name(device)
        out["cuda"] = str(torch.version.cuda)
    return out


def cpu_count() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def resolve_num_workers(value, device: torch.device, processes: int = 1) -> int:
    """``train.num_workers`` as a number: ``auto`` is 0 on the CPU and
    ``min(MAX_AUTO_WORKERS, CPUs // processes - 1)`` (at least 1) for a CUDA device."""
    if value is None or str(value).strip().lower() == "auto":
        if torch.device(device).type == "cpu":
            return 0
        return max(1, min(MAX_AUTO_WORKERS, cpu_count() // max(1, processes) - 1))
    return int(value)


def resolve_pin_memory(value, device: torch.device) -> bool:
    """``train.pin_memory``: ``auto`` pins the batches when they go to a CUDA device."""
    if value is None or str(value).strip().lower() == "auto":
        return torch.device(device).type == "cuda"
    return bool(value)


def resolve_amp(value, device: torch.device) -> str:
    """``train.amp`` as ``off``, ``bf16`` or ``fp16``.

    :raises ConfigError: bf16 or fp16 asked for on the CPU (mixed precision is a CUDA option:
        on the CPU it would be slower and change the figures), or bf16 on a card without it.
    """
    mode = str(value if value is not None else "auto").strip().lower()
    if mode not in AMP_MODES:
        raise ConfigError(f"train.amp={value!r}: expected one of {', '.join(AMP_MODES)}")
    device = torch.device(device)
    if device.type != "cuda":
        if mode in ("bf16", "fp16"):
            raise ConfigError(f"train.amp={mode} needs a CUDA device (this run is on {device}): "
                              f"use train.amp=auto or train.amp=off")
        return "off"
    if mode == "auto":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    if mode == "bf16" and not torch.cuda.is_bf16_supported():
        raise ConfigError(f"train.amp=bf16: {torch.cuda.get_device_name(device)} does not support "
                          f"bfloat16; use train.amp=fp16 (with a gradient scaler) or auto")
    return mode


def autocast(mode: str, device: torch.device):
    """The autocast context of a resolved ``mode`` (a no-op for ``off``)."""
    if mode == "off":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if mode == "bf16" else torch.float16
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)


def to_device(images, targets, device: torch.device):
    """A training batch (lists of image tensors and of target dicts) on ``device``;
    ``non_blocking`` so that pinned batches overlap the copy with the computation."""
    device = torch.device(device)
    if device.type == "cpu":
        return images, targets
    images = [im.to(device, non_blocking=True) for im in images]
    targets = [{k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v)
                for k, v in t.items()} for t in targets]
    return images, targets


def to_cpu(obj):
    """``obj`` (a state dict, nested dicts/lists of tensors) with every tensor on the CPU, so a
    checkpoint loads on a machine without the device it was trained on."""
    if torch.is_tensor(obj):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return type(obj)((k, to_cpu(v)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def model_device(model: torch.nn.Module) -> torch.device:
    """The device of a model's first parameter or buffer (the CPU for a model without any)."""
    for tensor in model.parameters():
        return tensor.device
    for tensor in model.buffers():
        return tensor.device
    return torch.device("cpu")


def peak_memory_mib(device: torch.device) -> float | None:
    """Peak memory allocated by PyTorch on a CUDA ``device`` since the last reset (MiB)."""
    device = torch.device(device)
    if device.type != "cuda":
        return None
    return round(torch.cuda.max_memory_allocated(device) / 2**20, 1)


def announce(log=print) -> torch.device:
    """The process's device, resolved (an error when it is unavailable) and named in the log:
    what a command that runs a model prints first."""
    device = resolve()
    log(f"device {describe(device)}")
    return device
