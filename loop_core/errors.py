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
