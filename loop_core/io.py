"""Atomic file writes: the one way LOOP puts anything on disk (temp file + fsync + rename).

A killed run never leaves a half-written file under the final name; the old file, if any,
stays intact until the new one is complete.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs) -> Iterator[Any]:
    """Open a temporary file beside ``path``; on a clean exit rename it over ``path``.

    :param mode: ``"w"`` (text, UTF-8 unless ``encoding`` is given) or ``"wb"``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open supports modes 'w' and 'wb', not {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    # mkstemp creates 0600; a file LOOP writes gets the mode open() would give it (0644 under
    # umask 022), so datasets, checkpoints and reports stay readable by other users/containers
    os.fchmod(fd, 0o666 & ~current_umask())
    if mode == "w":
        kwargs.setdefault("encoding", "utf-8")
        kwargs.setdefault("newline", "\n")
    try:
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        _commit(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        full = no_room(exc)
        if full is not None:
            from loop_core.errors import DiskFullError

            raise DiskFullError(
                f"{path}: no room to write it ([Errno {full.errno}] {full.strerror}: a full "
                f"disk, a quota or the file size limit); nothing half-written is left and the "
                f"old file, if any, is intact: free space (df -h {path.parent}) or raise the "
                f"limit (ulimit -f), then run the command again") from None
        raise


#: The errors of a write that found no room: a full disk, a quota, the file size limit.
NO_ROOM = frozenset(e for e in (errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", None)) if e)


def no_room(exc: BaseException) -> OSError | None:
    """The ``OSError`` of :data:`NO_ROOM` behind ``exc`` (itself, or what it was raised from or
    during: ``torch.save`` turns one into a ``RuntimeError``), or ``None``."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) and exc.errno in NO_ROOM:
            return exc
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return None


def _commit(tmp: str, path: Path) -> None:
    """The rename that publishes a finished file (one place, so tests can kill a run at it)."""
    os.replace(tmp, path)


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: read it by setting it, and put it straight back
    os.umask(mask)
    return mask


def remove_stale_temps(folder: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Delete the temporary files that a killed :func:`atomic_open` left in ``folder``
    (``.<name>.*.tmp``; every name when ``name`` is None). Only for a folder that no other
    process is writing at the same time. Returns what was removed."""
    folder = Path(folder)
    removed = []
    if folder.is_dir():
        for p in folder.glob(f".{name or '*'}.*.tmp"):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed.append(p)
    return removed


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, default=json_default) + "\n")


def atomic_save_torch(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` through a temporary file and a rename (checkpoints survive a kill)."""
    import torch

    with atomic_open(path, "wb") as fh:
        torch.save(obj, fh)


def read_record(path: str | os.PathLike, fix: str) -> dict:
    """The JSON object in ``path``, a file LOOP wrote for itself (a cell's record, a finished
    run's mark); :class:`~loop_core.errors.RecordError` naming the file, what is wrong and
    ``fix`` when it is truncated, not UTF-8 JSON or not an object."""
    from loop_core.errors import RecordError

    path = Path(path)
    try:
        value = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        why = f"not UTF-8 text (byte {exc.start})"
    except json.JSONDecodeError as exc:
        cut = exc.pos >= len(exc.doc.rstrip()) or exc.msg.startswith("Unterminated")
        why = (f"{'truncated' if cut else 'not'} JSON ({exc.msg} at line {exc.lineno} "
               f"column {exc.colno})")
    except RecursionError:
        why = "JSON nested too deep"
    else:
        if isinstance(value, dict):
            return value
        why = f"a JSON {type(value).__name__}, not the object LOOP writes there"
    raise RecordError(f"{path}: {why}: {fix}")


def json_default(obj: Any) -> Any:
    """``json.dumps(default=...)`` for NumPy arrays and scalars and paths."""
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")
