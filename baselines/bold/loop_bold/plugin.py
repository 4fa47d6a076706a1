"""Entry point of the `bold` baseline plugin (group `loop.plugins`)."""

from loop_core.hookspecs import hookimpl


@hookimpl
def loop_register_plugins(registry):
    """Register ``bold`` (kind ``baseline``): ``detector=bold``."""
    from loop_bold.baseline import CONFIG, build_bold

    registry.add("bold", build_bold, CONFIG, kind="baseline")
