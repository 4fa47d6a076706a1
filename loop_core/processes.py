"""Processes LOOP starts and the folders they write: a child that dies with its parent, and one
writer per output folder.

* :func:`die_with_parent` - called first thing in a worker or training rank: the process ends
  when the LOOP command that started it dies, even by ``kill -9`` (which runs no clean-up). A
  child left behind would go on writing the run's folder beside a rerun.
* :func:`out_lock` - the exclusive lock a command holds on its ``out`` (``out/.loop.lock``) while
  it writes there: a second ``loop label``, ``loop train`` or ``loop compare`` on the same folder
  is refused with one line instead of interleaving its writes with the first one's.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from pathlib import Path
from typing import Iterator

from loop_core.errors import UserError

#: The lock file a command holds in its output folder.
LOCK_NAME = ".loop.lock"

#: Seconds between two looks at the parent's id where ``PR_SET_PDEATHSIG`` is not available.
PARENT_POLL_S = 1.0


def die_with_parent(parent_pid: int, poll_s: float = PARENT_POLL_S) -> None:
    """End this process when ``parent_pid`` (the process that started it) dies, however it
    dies: Linux's ``PR_SET_PDEATHSIG`` (the kernel sends ``SIGKILL`` the moment the parent
    ends), and everywhere a daemon thread that looks at ``os.getppid()`` every ``poll_s``
    seconds (a child whose parent died is adopted by another process)."""
    import signal

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux: the watch below does it
        pass
    if os.getppid() != parent_pid:  # the parent died before the line above
        os._exit(1)

    def watch():
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="loop-parent-watch", daemon=True).start()


class FolderBusy(UserError):
    """Another LOOP command holds the lock of the output folder; the message names the folder,
    that command's pid and the fix."""


@contextlib.contextmanager
def out_lock(out: str | os.PathLike, command: str) -> Iterator[Path]:
    """Hold the exclusive lock of output folder ``out`` (created if missing) for the ``with``
    block; :class:`FolderBusy` at once (no wait) when another process holds it.

    The lock is ``fcntl.flock`` on ``out/.loop.lock``: the kernel releases it when its holder
    ends, ``kill -9`` included, so a killed run never leaves a folder locked. The file stays
    while the folder holds anything else; it records the holder's pid and command for the
    message of the one refused. A folder this call created and that is still empty at the end
    (the command stopped before writing) is removed, lock file included. Where ``fcntl`` is
    missing (Windows) there is no lock."""
    folder = Path(out)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield path
        return
    fd = _locked(path, folder, fcntl)
    try:
        with contextlib.suppress(OSError):  # who holds it, for the message (a full disk: none)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} loop {command}\n".encode())
        yield path
    finally:
        if created:  # nothing written: the folder goes (the lock file first, still held)
            with contextlib.suppress(OSError):
                if [p.name for p in folder.iterdir()] == [LOCK_NAME]:
                    path.unlink()
                    folder.rmdir()
        os.close(fd)  # releases the lock


def _locked(path: Path, folder: Path, fcntl) -> int:
    """A descriptor of ``path`` holding its exclusive lock, or :class:`FolderBusy`. A lock
    won on a file that another holder removed meanwhile (it is no longer ``path``) is taken
    again on the file now there."""
    for _ in range(10):
        folder.mkdir(parents=True, exist_ok=True)  # again: its last holder may have removed it
        try:  # never through a link: the lock file is truncated and written
            fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o666)
        except OSError as exc:
            from loop_core.errors import PathError

            if path.is_symlink():
                raise PathError(f"{path} is a symbolic link: LOOP writes its lock there; remove "
                                f"it (rm {path}) or give another out=") from None
            raise PathError(f"{path}: cannot create LOOP's lock file in out ({exc.strerror}); "
                            f"give an out= folder you can write") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FolderBusy(
                f"out={folder} is in use by {_holder(path)} (it holds {path}): wait for it to "
                f"end, or give this run another out=") from None
        try:
            if os.stat(path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)  # removed by its last holder after we opened it: again
    raise FolderBusy(f"out={folder}: its lock file {path} keeps changing; give this run "
                     f"another out=")


def _holder(path: Path) -> str:
    """``"another LOOP command (pid 1234, loop train)"`` from a lock file, as far as it can be
    read."""
    try:
        pid, _, what = path.read_text(encoding="utf-8", errors="replace").strip().partition(" ")
    except OSError:
        pid, what = "", ""
    if not pid.isdigit():
        return "another LOOP command (pid unknown)"
    return f"another LOOP command (pid {pid}{', ' + what if what else ''})"
