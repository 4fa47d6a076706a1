"""Moved to :mod:`loop_core.compare.report`; this name stays importable."""

import sys

from loop_core.compare import report as _moved

sys.modules[__name__] = _moved
