"""The errors that mean "the user gave LOOP something wrong", as opposed to a bug in LOOP.

The ``loop`` console script prints a :class:`UserError` as one line (``loop <command>:
<message>``) and exits with status 2, without a traceback; any other exception is a bug and keeps
its traceback. Each subclass names the file or option at fault and what was expected.
"""

from __future__ import annotations


class UserError(Exception):
    """Base of every error caused by the user's input (a file, a config, an option)."""


class ConfigError(UserError, ValueError):
    """A config value of the wrong type or out of range; the message names the key and the fix."""


class CheckpointError(UserError, ValueError):
    """A file that is not a LOOP checkpoint, or a checkpoint that does not fit this run."""


class PathError(UserError, ValueError):
    """A path that would make LOOP delete, write or read outside the folder it works in (a
    symbolic link inside an output folder, a recorded path that is absolute or climbs out with
    ``..``); the message names the path and the fix."""


class RecordError(UserError, ValueError):
    """A file LOOP wrote for itself (a cell's record, a finished run's mark) that is truncated,
    not JSON, or not what LOOP writes there; the message names the file and the fix."""


class DiskFullError(UserError, OSError):
    """A write that failed for want of room: a full disk (``ENOSPC``), a quota (``EDQUOT``) or
    the file size limit (``EFBIG``, ``ulimit -f``); the message names the file and the fix. The
    file's old content, if any, is intact (:func:`loop_core.io.atomic_open`)."""
