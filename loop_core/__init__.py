"""LOOP: 3-DoF poses (x, y, heading) of parts on a table from any 2D object detector.

Public API (docs/architecture.md): ``loop_core.geometry``, ``loop_core.codec``,
``loop_core.evaluation``, ``loop_core.labeling``. Importing this package has no side effects.
"""

__version__ = "0.1.0"
