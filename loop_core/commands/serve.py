"""``loop serve``: a trained model's poses over HTTP and WebSocket (:mod:`loop_core.cell.service`)."""

from __future__ import annotations

HELP = "serve a trained model's poses over HTTP (POST /predict, /health, /metrics) and a live page of a camera"


def build(cfg):
    """``(app, service)`` of the config (loads the model; no server started)."""
    from loop_core.cell.service import PoseService, check_bind, make_app
    from loop_core.cell.stream import FrameStream
    from loop_core.commands.predict import refine_only_output, resolve_threshold
    from loop_core.errors import ConfigError
    from loop_core.methods import loop_predictor
    from loop_core.model_io import classes_of

    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as err:
        raise ConfigError(f"loop serve needs Starlette and uvicorn ({err.name} is not installed): "
                          f"pip install 'loop-core[serve]' (make install has them)") from None
    check_bind(cfg.host, cfg.token)
    for key in ("max_bytes", "max_pixels", "max_waiting", "port"):
        value = cfg.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"{key}={value!r}: a whole number >= 1")
    if not (isinstance(cfg.fps, (int, float)) and 0 < float(cfg.fps) <= 1000):
        raise ConfigError(f"fps={cfg.fps!r}: frames per second, a number in (0, 1000]")
    camera = None
    if str(cfg.source).startswith("genicam://"):  # its options checked before the model loads
        from loop_core.cell.genicam import GenICamSource
        from loop_core.model_io import to_plain

        options = to_plain(cfg.genicam)
        try:
            camera = GenICamSource.parse(cfg.source, options.get("cti"),
                                         options.get("pixel_format"), options.get("timeout_s", 10))
            camera.producers()
        except (ValueError, RuntimeError) as err:
            raise ConfigError(str(err)) from None
    calib = None
    if cfg.calibration:
        from loop_core.cell.calibration import Calibration

        calib = Calibration.load(cfg.calibration)
    from loop_core.commands.predict import robot_frame

    handeye = robot_frame(cfg, calib)
    predictor, meta = loop_predictor(cfg.checkpoint, batch_size=1,
                                     wrapper_overrides=cfg.get("wrapper") or None)
    threshold, _ = resolve_threshold(cfg.score_threshold, meta)
    refine_only_output(predictor, threshold)
    service = PoseService(predictor, [c.name for c in classes_of(meta)], threshold, calib,
                          cfg.max_bytes, cfg.max_pixels, cfg.max_waiting, model=str(cfg.checkpoint),
                          handeye=handeye)
    from loop_core.model_health import warning

    service.weak = warning(meta)  # printed by main, in /health
    refiner, fits = predictor.pose_refiner, (meta.get("pose_check") or {}).get("fits")
    if cfg.get("self_check", True) and refiner is not None and fits:
        from loop_core.pose.shift import ShiftCheck

        service.shift = ShiftCheck(refiner, fits, service.names)
    stream = None
    if cfg.source is not None:
        stream = FrameStream(cfg.source, service, float(cfg.fps), bool(cfg.loop_video),
                             genicam=camera)
    return make_app(service, cfg.token, stream), service


def main(cfg) -> int:
    import uvicorn

    app, service = build(cfg)
    print(f"serving {cfg.checkpoint} on http://{cfg.host}:{cfg.port} (score >= "
          f"{service.threshold:g}{', table mm' if service.calibration else ''}"
          f"{', live page at /' if cfg.source is not None else ''}); Ctrl-C stops")
    if service.weak:
        print(service.weak)
    uvicorn.run(app, host=str(cfg.host), port=int(cfg.port), log_level="warning")
    return 0
