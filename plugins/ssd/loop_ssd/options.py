"""Plain-dict view of a detector config node (dict or OmegaConf), checked against the defaults."""

from __future__ import annotations


def options(cfg, defaults: dict, plugin: str) -> dict:
    """``{**defaults, **cfg}`` without the registry's ``name``/``kind``; unknown keys are an error."""
    if cfg is None:
        cfg = {}
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            cfg = OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover - hydra is a core dependency
        pass
    opts = {k: v for k, v in dict(cfg).items() if k not in ("name", "kind")}
    unknown = sorted(set(opts) - set(defaults))
    if unknown:
        raise ValueError(f"unknown detector option(s) {unknown} for {plugin}; valid: "
                         f"{', '.join(defaults)}")
    return {**defaults, **opts}
