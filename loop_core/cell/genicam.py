"""Frames of a GenICam industrial camera (GigE Vision, USB3 Vision, ...) through ``harvesters``
and the camera vendor's GenTL producer (a ``.cti`` file): ``loop serve source=genicam://``.

The source and its options (``loop serve``'s ``genicam.*``)::

    source=genicam://               the first camera the producers list
    source=genicam://2              the third one
    source=genicam://SERIAL         the camera whose serial number, id or user-defined name it is
    genicam.cti=/opt/x/p.cti        with that producer (several: genicam.cti=[a.cti,b.cti])
    genicam.pixel_format=Mono8      the camera's PixelFormat set before it starts

Without ``genicam.cti`` the producers are the ``.cti`` files of the folders in ``GENICAM_GENTL64_PATH``
(the GenTL standard's variable, which vendors' SDKs set). ``harvesters`` is an optional extra
(``pip install harvesters``, Apache-2.0; it brings EMVA's ``genicam`` package): LOOP imports it
only for a ``genicam://`` source. Frames come out as BGR ``uint8`` whatever the camera sends
(Mono8-16, RGB8, BGR8, RGBa8, BGRa8 and the four 8-bit Bayer mosaics).
"""

from __future__ import annotations

import glob
import os
import threading
from dataclasses import dataclass
from urllib.parse import unquote

import numpy as np

SCHEME = "genicam://"
#: GenICam's Bayer names (the first row's first two pixels) -> OpenCV's conversion (OpenCV names a
#: mosaic by the second row's second and third pixels: GenICam's RG is OpenCV's BG)
BAYER = {"BayerRG8": "COLOR_BayerBG2BGR", "BayerBG8": "COLOR_BayerRG2BGR",
         "BayerGR8": "COLOR_BayerGB2BGR", "BayerGB8": "COLOR_BayerGR2BGR"}
FORMATS = ("Mono8", "Mono10", "Mono12", "Mono14", "Mono16", "RGB8", "BGR8", "RGBa8", "BGRa8",
           *BAYER)


@dataclass(frozen=True)
class GenICamSource:
    """A parsed ``genicam://`` source: ``device`` (``None``: the first; an index; or a serial
    number, id or user-defined name), the producers' paths, the PixelFormat to set."""

    device: int | str | None = None
    cti: tuple[str, ...] = ()
    pixel_format: str | None = None
    timeout_s: float = 10.0

    @classmethod
    def parse(cls, source: str, cti=None, pixel_format: str | None = None,
              timeout_s: float = 10.0) -> GenICamSource:
        """``source`` (``genicam://[DEVICE]``) with ``loop serve``'s ``genicam.*`` options
        (``cti``: a path or a list of them); a ``ValueError`` names what is wrong."""
        text = str(source)
        if not text.startswith(SCHEME):
            raise ValueError(f"source={text}: a GenICam camera is genicam://[DEVICE]")
        name = unquote(text[len(SCHEME):]).strip("/")
        if any(c in name for c in "?&="):
            raise ValueError(f"source={text}: the producer and the pixel format are options of "
                             "their own: genicam.cti=PATH genicam.pixel_format=NAME")
        device: int | str | None = int(name) if name.isdigit() else (name or None)
        paths = () if cti is None else (cti,) if isinstance(cti, str) else tuple(cti)
        if pixel_format is not None and str(pixel_format) not in FORMATS:
            raise ValueError(f"genicam.pixel_format={pixel_format} is not one LOOP converts; "
                             f"choose one of {', '.join(FORMATS)}")
        try:
            timeout = float(timeout_s)
        except (TypeError, ValueError):
            timeout = -1.0
        if not timeout > 0:
            raise ValueError(f"genicam.timeout_s={timeout_s!r}: a number of seconds > 0")
        return cls(device, tuple(str(p) for p in paths),
                   None if pixel_format is None else str(pixel_format), timeout)

    def producers(self) -> list[str]:
        """The ``.cti`` files to load: ``cti=``, or those of ``GENICAM_GENTL64_PATH``'s folders;
        a ``RuntimeError`` with the fix when there are none or one is missing."""
        if self.cti:
            missing = [p for p in self.cti if not os.path.isfile(p)]
            if missing:
                raise RuntimeError(f"GenTL producer {missing[0]} not found (genicam.cti= takes "
                                   "the path of your camera vendor's .cti file)")
            return list(self.cti)
        folders = [d for d in os.environ.get("GENICAM_GENTL64_PATH", "").split(os.pathsep) if d]
        found = sorted(p for d in folders for p in glob.glob(os.path.join(d, "*.cti")))
        if not found:
            raise RuntimeError("no GenTL producer (.cti): give genicam.cti=/path/to/producer.cti "
                               "or set GENICAM_GENTL64_PATH to the folder your camera vendor's SDK "
                               "installed it in")
        return found


def to_bgr(data: np.ndarray, width: int, height: int, data_format: str) -> np.ndarray:
    """A GenICam image buffer (1-D, as harvesters gives it) as ``(height, width, 3)`` uint8 BGR.

    Mono10-16 are scaled to 8 bits by their bit depth; an unknown format is a ``ValueError``
    naming it and the formats LOOP converts."""
    import cv2

    fmt = str(data_format)
    if fmt.startswith("Mono"):
        bits = int(fmt[4:] or 8)
        grey = np.asarray(data).reshape(height, width)
        if bits > 8:
            grey = (grey.astype(np.uint32) >> (bits - 8)).clip(0, 255).astype(np.uint8)
        return cv2.cvtColor(np.ascontiguousarray(grey, np.uint8), cv2.COLOR_GRAY2BGR)
    if fmt in BAYER:
        mosaic = np.ascontiguousarray(np.asarray(data, np.uint8).reshape(height, width))
        return cv2.cvtColor(mosaic, getattr(cv2, BAYER[fmt]))
    channels = {"RGB8": 3, "BGR8": 3, "RGBa8": 4, "BGRa8": 4}.get(fmt)
    if channels is None:
        raise ValueError(f"the camera sends {fmt}, which LOOP does not convert; set one of "
                         f"{', '.join(FORMATS)} with genicam.pixel_format=NAME")
    image = np.asarray(data, np.uint8).reshape(height, width, channels)[..., :3]
    return np.ascontiguousarray(image[..., ::-1] if fmt.startswith("RGB") else image)


def _harvester():
    try:
        from harvesters.core import Harvester
    except ImportError:
        raise RuntimeError("a genicam:// source needs harvesters: pip install harvesters "
                           "(docs/cell.md, \"A GenICam camera\")") from None
    return Harvester()


def _info(device_info, key: str) -> str | None:
    """A device's ``key`` (``serial_number``, ``id_``, ...), ``None`` where the producer has none
    (GenTL raises for a field a device does not report)."""
    try:
        value = getattr(device_info, key)
    except Exception:  # noqa: BLE001 - genicam's NotAvailableException and kin
        return None
    return None if value is None else str(value)


def _selector(harvester, device) -> int:
    """The index in ``harvester.device_info_list`` of ``device``; the error lists the cameras."""
    infos = harvester.device_info_list
    names = [f"{i}: {_info(d, 'display_name')} (serial {_info(d, 'serial_number')})"
             for i, d in enumerate(infos)]
    if not infos:
        raise RuntimeError("the GenTL producers list no camera (is it connected and powered, "
                           "and on this machine's network?)")
    if device is None:
        return 0
    if isinstance(device, int):
        if device < len(infos):
            return device
    else:
        for i, d in enumerate(infos):
            if device in {_info(d, k) for k in ("serial_number", "id_", "user_defined_name")}:
                return i
    raise RuntimeError(f"no camera {device!r}; the producers list {'; '.join(names)}")


def frames(spec: GenICamSource | str, stop: threading.Event | None = None):
    """BGR ``uint8`` frames of the GenICam camera ``spec`` (a :class:`GenICamSource`, or a
    ``genicam://`` string with the default options) until ``stop`` is set; a ``RuntimeError``
    says why the camera could not be opened, or that no frame came for ``timeout_s``."""
    if not isinstance(spec, GenICamSource):
        spec = GenICamSource.parse(spec)
    stop = stop or threading.Event()
    harvester = _harvester()
    from harvesters.core import TimeoutException
    try:
        for path in spec.producers():
            harvester.add_file(path)
        harvester.update()
        acquirer = harvester.create(_selector(harvester, spec.device))
        try:
            if spec.pixel_format:
                acquirer.remote_device.node_map.PixelFormat.value = spec.pixel_format
            acquirer.start()
            waited = 0.0
            while not stop.is_set():
                try:
                    with acquirer.fetch(timeout=1.0) as buffer:
                        part = buffer.payload.components[0]
                        image = to_bgr(part.data, int(part.width), int(part.height),
                                       part.data_format)
                except TimeoutException:
                    waited += 1.0
                    if waited >= spec.timeout_s:
                        raise RuntimeError(f"no frame from the camera for {spec.timeout_s:g} s "
                                           "(is it triggered, or acquiring?)") from None
                    continue
                waited = 0.0
                yield image
        finally:
            try:
                acquirer.stop()
            finally:
                acquirer.destroy()
    finally:
        harvester.reset()
