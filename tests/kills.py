"""A kill at a chosen write, for the tests that a killed run leaves whole files and resumes
(tests/test_train.py, tests/labeling/test_runner.py)."""

from __future__ import annotations

from loop_core import io as loop_io


class Killed(BaseException):
    """A kill: not an Exception, so no handler of LOOP's (a per-video one included) swallows it."""


def killed_at(monkeypatch, n: int, call) -> bool:
    """Run ``call`` with the n-th atomic rename (``loop_core.io._commit``) raising
    :class:`Killed`; True if it was (False: ``call`` made fewer than ``n`` writes)."""
    real = loop_io._commit
    count = {"n": 0}

    def commit(tmp, path):
        count["n"] += 1
        if count["n"] == n:
            raise Killed()
        real(tmp, path)

    monkeypatch.setattr(loop_io, "_commit", commit)
    try:
        call()
        return False
    except Killed:
        return True
    finally:
        monkeypatch.setattr(loop_io, "_commit", real)
