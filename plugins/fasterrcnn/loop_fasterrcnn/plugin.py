"""Entry point of the `fasterrcnn` detector plugin (group `loop.plugins`)."""

from loop_core.hookspecs import hookimpl


@hookimpl
def loop_register_plugins(registry):
    """Registers nothing yet: the detector arrives with its issue."""
