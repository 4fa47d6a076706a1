"""Entry point of the `bold` baseline plugin (group `loop.plugins`)."""

from loop_core.hookspecs import hookimpl


@hookimpl
def loop_register_plugins(registry):
    """Registers nothing yet: the baseline arrives with its issue."""
