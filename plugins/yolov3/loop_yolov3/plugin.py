"""Entry point of the `yolov3` detector plugin (group `loop.plugins`)."""

from loop_core.hookspecs import hookimpl


@hookimpl
def loop_register_plugins(registry):
    """Registers nothing yet: the detector arrives with its issue."""
