"""Processes LOOP starts: a child that dies with its parent.

* :func:`die_with_parent` - called first thing in a worker or training rank: the process ends
  when the LOOP command that started it dies, even by ``kill -9`` (which runs no clean-up). A
  child left behind would go on writing the run's folder beside a rerun.
"""

from __future__ import annotations

import os
import threading
import time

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
