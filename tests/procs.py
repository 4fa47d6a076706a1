"""Processes seen through Linux's ``/proc``, for the tests that kill a parent and look for its
children (tests/test_train_distributed.py, tests/labeling/test_runner.py)."""

from __future__ import annotations

from pathlib import Path


def _state_and_parent(stat: str) -> tuple[str, int]:
    fields = stat.rsplit(")", 1)[1].split()  # the name in parentheses may hold spaces
    return fields[0], int(fields[1])


def children(pid: int) -> list[int]:
    """The live (not zombie) child processes of ``pid``."""
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                state, parent = _state_and_parent((entry / "stat").read_text())
            except OSError:
                continue
            if parent == pid and state != "Z":
                kids.append(int(entry.name))
    return kids


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (exists and is not a zombie)."""
    try:
        return _state_and_parent(Path(f"/proc/{pid}/stat").read_text())[0] != "Z"
    except OSError:
        return False


def wait_gone(pids: list[int], seconds: float) -> list[int]:
    """Wait up to ``seconds`` for ``pids`` to end; those still alive then."""
    import time

    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.2)
    return [p for p in pids if alive(p)]


def kill_all(pids: list[int]) -> None:
    """SIGKILL every one of ``pids`` still alive (a test's clean-up)."""
    import os
    import signal

    for p in pids:
        if alive(p):
            os.kill(p, signal.SIGKILL)
