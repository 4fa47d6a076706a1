"""The error every dataset reader raises on bad input: it names the file, the line and the fix."""

from __future__ import annotations

from pathlib import Path

from loop_core.errors import UserError


class FormatError(UserError, ValueError):
    """Bad dataset input.

    :param path: the offending file.
    :param line: 1-based line number, or ``None`` when the problem is the whole file.
    :param problem: what is wrong, e.g. ``"unknown class 'glu'"``.
    :param fix: what to do about it, e.g. ``"use one of: glue, clip"``.
    """

    def __init__(self, path: str | Path, line: int | None, problem: str, fix: str = ""):
        self.path = Path(path)
        self.line = line
        self.problem = problem
        self.fix = fix
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        message = f"{where}: {problem}"
        if fix:
            message += f" (fix: {fix})"
        super().__init__(message)
