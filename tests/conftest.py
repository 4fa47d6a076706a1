"""Shared fixtures: Hydra compose on LOOP's search path, the toy datasets, a live server."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite trains on the CPU wherever it runs (its exactness tests are CPU facts: a GPU's sums are
# not bit-reproducible); tests/test_device.py names `cuda` where it means the GPU.
os.environ.setdefault("LOOP_DEVICE", "cpu")


@pytest.fixture
def toy(request, tmp_path):
    """A fresh toy dataset for each test (tests edit its files): ``make_toy_dataset``'s
    ``random`` layout (loop_core.kit.testing: glue, clip and nut, every symmetry), 2 scenes
    (``toy_00`` train, ``toy_01`` simple) of 3 frames of 64x48 px, 3 parts a frame, under
    ``tmp_path / "src"``. A test module changes the arguments with ``TOY = {...}``
    (tests/data/test_torch_dataset.py: 40x30 px)."""
    from loop_core.kit.testing import make_toy_dataset

    return make_toy_dataset(tmp_path / "src", **getattr(request.module, "TOY", {}))


@pytest.fixture(scope="module")
def training_toy(request, tmp_path_factory):
    """The toy dataset that the training tests train on, one per test module (nothing edits
    it): ``make_toy_dataset``'s ``pair`` layout (a plate and a tile a frame, a heading notch
    each: what a tiny detector learns in a few epochs), 2 scenes (``toy_00`` train, ``toy_01``
    simple) of 6 frames of 128x96 px. A test module changes the arguments with
    ``TRAINING_TOY = {...}`` (tests/test_device.py: 8 frames a scene)."""
    from loop_core.kit.testing import make_toy_dataset

    args = {"frames": 6, **getattr(request.module, "TRAINING_TOY", {})}
    return make_toy_dataset(tmp_path_factory.mktemp("toy"), layout="pair", **args)


@pytest.fixture
def compose():
    """``compose(config_name, overrides)`` against LOOP's conf/ with the installed plugins."""
    from loop_core.config import compose as loop_compose

    def _compose(config_name: str = "config", overrides=()):
        return loop_compose(config_name, list(overrides))

    return _compose


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def live_server():
    """A real uvicorn server on loopback in a thread: ``start(app) -> base url``
    (tests/cell/test_service.py, tests/cell/test_page.py)."""
    import threading
    import time

    import uvicorn

    servers = []

    def start(app):
        port = _free_port()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        for _ in range(200):
            if server.started:
                break
            time.sleep(0.02)
        servers.append((server, thread))
        return f"http://127.0.0.1:{port}"

    yield start
    for server, thread in servers:
        server.should_exit = True
        thread.join(5)


@pytest.fixture(autouse=True)
def _no_log_files_left_behind():
    """A `loop` command run in-process (Hydra's job logging) adds file handlers to the loggers
    that write into the test's tmp_path; left behind, a later test's logging (httpx's request
    lines from a client thread) tries to reopen a file under a removed folder and raises. Each
    test's new file handlers are closed and removed after it."""
    import logging

    def file_handlers():
        loggers = [logging.getLogger()] + [v for v in logging.Logger.manager.loggerDict.values()
                                           if isinstance(v, logging.Logger)]
        return {(lg, h) for lg in loggers for h in lg.handlers
                if isinstance(h, logging.FileHandler)}

    before = file_handlers()
    yield
    for logger, handler in file_handlers() - before:
        logger.removeHandler(handler)
        handler.close()
