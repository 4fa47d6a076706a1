"""The live page of `loop serve` in a real browser: headless Chromium loads `/` from a real
uvicorn server on loopback, receives poses over the WebSocket from a video source, and its DOM
lists the parts with their table millimetres; a screenshot shows the boxes. Skipped, saying so,
where Debian's `chromium` is not installed (`apt-get install chromium`)."""

from __future__ import annotations

import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine: "
                                "`apt-get install chromium` (Debian) runs the live page's browser test")

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--window-size=800,700",
         "--virtual-time-budget=5000"]


def test_the_page_shows_the_parts_and_their_millimetres(tmp_path, live_server):
    from tests.cell.test_service import BrightnessModel

    from loop_core.cell.calibration import Board, Calibration
    from loop_core.cell.service import PoseService, make_app
    from loop_core.cell.stream import FrameStream

    video = tmp_path / "video"
    video.mkdir()
    for i in range(20):
        image = np.full((240, 320, 3), 90, np.uint8)
        image[100 + i, 50 + 5 * i] = 255
        cv2.imwrite(str(video / f"{i:04d}.png"), image)
    # a camera of 0.5 mm per pixel, no lens distortion
    calib = Calibration(np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]]), np.zeros(5),
                        (320, 240), np.diag([0.5, 0.5, 1.0]), 0.1, 0.05, Board(9, 6, 25.0), 10)
    service = PoseService(BrightnessModel(0.01), ["small", "large"], 0.1, calib)
    url = live_server(make_app(service, stream=FrameStream(video, service, fps=10, loop_video=True)))
    dom = subprocess.run([CHROMIUM, *FLAGS, "--dump-dom", url + "/"], capture_output=True,
                         text=True, timeout=120).stdout
    assert '<div id="status">live</div>' in dom
    rows = re.findall(r'<tr class="part">(.*?)</tr>', dom, flags=re.S)
    assert len(rows) == 1, dom[-2000:]
    cells = re.findall(r"<td>(.*?)</td>", rows[0])
    assert cells[0] == "large"
    x_px, y_px, x_mm, y_mm = (float(cells[k]) for k in (2, 3, 5, 6))
    assert x_mm == pytest.approx(x_px * 0.5, abs=0.06) and y_mm == pytest.approx(y_px * 0.5, abs=0.06)
    assert int(re.search(r'<span id="frame">(\d+)</span>', dom).group(1)) >= 1
    # the box and its label are drawn in colour on grey once a pose has come over the socket,
    # in real time: a screenshot taken before the first message shows the page without them,
    # so up to three are taken (one in five came too early on the 2-core VM)
    coloured = []
    for attempt in range(3):
        shot = tmp_path / f"page_{attempt}.png"
        subprocess.run([CHROMIUM, *FLAGS, f"--screenshot={shot}", url + "/"], capture_output=True,
                       timeout=120)
        image = cv2.imread(str(shot))
        coloured.append(int((cv2.cvtColor(image, cv2.COLOR_BGR2HSV)[..., 1] > 120).sum()))
        if coloured[-1] > 20:
            break
    assert coloured[-1] > 20, coloured
