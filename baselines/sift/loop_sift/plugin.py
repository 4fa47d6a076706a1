"""Entry point of the `sift` baseline plugin (group `loop.plugins`)."""

from loop_core.hookspecs import hookimpl


@hookimpl
def loop_register_plugins(registry):
    """Register ``sift`` (kind ``baseline``): ``detector=sift``."""
    from loop_sift.baseline import CONFIG, build_sift

    registry.add("sift", build_sift, CONFIG, kind="baseline")
