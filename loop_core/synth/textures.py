"""Print and surface textures made from real photographs that ship inside installed packages.

Photographs come from ``skimage.data`` (astronaut, chelsea, coffee, rocket, camera, brick, grass,
gravel, ... mostly CC0 / public domain) and ``sklearn.datasets.load_sample_images`` (china,
flower; CC-BY 2.0). Nothing is downloaded. Every image is returned as BGR ``uint8`` ``(H, W, 3)``.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

# Names usable with :func:`photo`; the first group from skimage.data, then sklearn's two.
SKIMAGE_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "camera", "brick", "grass",
                  "gravel", "hubble_deep_field", "immunohistochemistry", "colorwheel", "moon",
                  "coins", "cell", "text", "page", "clock")
SKLEARN_PHOTOS = ("china", "flower")
PHOTOS = SKIMAGE_PHOTOS + SKLEARN_PHOTOS


def _sklearn_image(name: str) -> np.ndarray:
    """One of ``sklearn.datasets.load_sample_images``, read from the installed package's files
    (the same JPEGs, without importing scikit-learn, which takes more than a second)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("sklearn")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("scikit-learn is needed for the photographs 'china' and 'flower'"
                                  " (pip install scikit-learn)")
    path = Path(list(spec.submodule_search_locations)[0]) / "datasets" / "images" / f"{name}.jpg"
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:  # an unusual install layout: the public loader
        from sklearn.datasets import load_sample_image

        img = cv2.cvtColor(load_sample_image(f"{name}.jpg"), cv2.COLOR_RGB2BGR)
    return img


# skimage.data's function name -> its file in the installed package's data folder
_SKIMAGE_FILES = {"astronaut": "astronaut.png", "chelsea": "chelsea.png", "coffee": "coffee.png",
                  "rocket": "rocket.jpg", "camera": "camera.png", "brick": "brick.png",
                  "grass": "grass.png", "gravel": "gravel.png",
                  "hubble_deep_field": "hubble_deep_field.jpg", "immunohistochemistry": "ihc.png",
                  "colorwheel": "color.png", "moon": "moon.png", "coins": "coins.png",
                  "cell": "cell.png", "text": "text.png", "page": "page.png",
                  "clock": "clock_motion.png"}


def _skimage_file(name: str) -> np.ndarray | None:
    """One of ``skimage.data``'s photographs read straight from the installed package's file with
    Pillow, the decoder skimage's own ``imread`` uses (the same pixels, tested), without importing
    ``skimage.io`` and SciPy (about 2 s of CPU in every generator worker); ``None`` when the
    file is not where this version of scikit-image keeps it."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = Path(list(spec.submodule_search_locations)[0]) / "data" / _SKIMAGE_FILES[name]
    if not path.is_file():
        return None
    from PIL import Image

    with Image.open(path) as im:
        if im.mode not in ("L", "RGB", "RGBA"):
            return None
        return np.asarray(im)


@lru_cache(maxsize=None)
def photo(name: str) -> np.ndarray:
    """A packaged photograph by name (see ``PHOTOS``) as BGR ``uint8`` ``(H, W, 3)``; read-only."""
    if name in SKLEARN_PHOTOS:
        img = _sklearn_image(name)
    elif name in SKIMAGE_PHOTOS:
        img = _skimage_file(name)
        if img is None:  # another layout of the package: its public loader
            import skimage.data

            img = getattr(skimage.data, name)()
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGR)
        else:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    else:
        raise KeyError(f"unknown photograph {name!r}; choose one of: {', '.join(PHOTOS)}")
    img = np.ascontiguousarray(img)
    img.setflags(write=False)
    return img


def photo_patch(name: str, size: tuple[int, int], crop: tuple[float, float, float] = (0.5, 0.5, 0.6),
                tint: tuple[float, float, float] | None = None, tint_amount: float = 0.0) -> np.ndarray:
    """A crop of a photograph resized to ``size = (width, height)`` pixels, optionally tinted.

    :param crop: ``(u, v, f)``: centre of the crop in fractions of the photo, and its size as a
        fraction of the photo's shorter side (the crop has the aspect ratio of ``size``).
    :param tint: a BGR colour blended in with weight ``tint_amount`` (0..1), in multiply mode.
    :return: BGR ``uint8`` ``(height, width, 3)``.
    """
    img = photo(name)
    ph, pw = img.shape[:2]
    w, h = max(int(size[0]), 1), max(int(size[1]), 1)
    side = crop[2] * min(ph, pw)
    cw, ch = side * min(1.0, w / h), side * min(1.0, h / w)
    x0 = np.clip(crop[0] * pw - cw / 2, 0, pw - cw)
    y0 = np.clip(crop[1] * ph - ch / 2, 0, ph - ch)
    m = np.array([[w / cw, 0, -x0 * w / cw], [0, h / ch, -y0 * h / ch]])
    out = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_AREA if cw > w else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)
    if tint is not None and tint_amount > 0:
        t = np.asarray(tint, np.float32) / 255.0
        f = out.astype(np.float32)
        out = np.clip(f * (1 - tint_amount) + f * t * tint_amount * 1.6, 0, 255).astype(np.uint8)
    return out


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float,
                 octaves: int = 3) -> np.ndarray:
    """Band-limited value noise in about ``[-1, 1]``, ``float32 (H, W)``.

    :param cell: size in pixels of the coarsest feature; each octave halves it.
    """
    h, w = shape
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        c = max(cell / (2 ** o), 1.0)
        gh, gw = int(np.ceil(h / c)) + 2, int(np.ceil(w / c)) + 2
        grid = rng.standard_normal((gh, gw), dtype=np.float32)
        up = cv2.resize(grid, (int(gw * c), int(gh * c)),
                        interpolation=cv2.INTER_CUBIC if c >= 6 else cv2.INTER_LINEAR)
        out += amp * up[:h, :w]
        total += amp
        amp *= 0.5
    return out / (total * 1.2)


def draw_text(img: np.ndarray, text: str, org_px: tuple[float, float], height_px: float,
              color: tuple[int, int, int], thickness: float | None = None,
              font: int = cv2.FONT_HERSHEY_DUPLEX) -> None:
    """Draw ``text`` in place with its baseline-left corner at ``org_px`` and a cap height of
    about ``height_px`` pixels (anti-aliased)."""
    scale = max(height_px / 22.0, 0.05)
    thick = max(1, int(round(thickness if thickness is not None else scale * 1.6)))
    cv2.putText(img, text, (int(round(org_px[0])), int(round(org_px[1]))), font, scale,
                color, thick, cv2.LINE_AA)


def text_width(text: str, height_px: float, font: int = cv2.FONT_HERSHEY_DUPLEX) -> float:
    """Width in pixels that :func:`draw_text` gives ``text`` at ``height_px``."""
    scale = max(height_px / 22.0, 0.05)
    thick = max(1, int(round(scale * 1.6)))
    (tw, _), _ = cv2.getTextSize(text, font, scale, thick)
    return float(tw)
