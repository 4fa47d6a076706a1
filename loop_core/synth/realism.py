"""Physically motivated appearance change: a part does not look like its first-frame template.

Five effects, each with its own strength in :class:`RealismConfig` (the ``realism:`` node of a
preset's ``synth:`` recipe; 0 turns an effect off, and with every strength at 0 the renderer makes
the same bytes as before these effects existed):

* **lighting**: a lamp fixed in the room (``light_azimuth_deg``, ``light_elevation_deg``,
  ``light_distance_mm`` from the table centre). Each part gets a height map made from its shape
  (a rounded rim of its own radius: a cylinder across a battery or a glue stick, a small round on
  a moulded slab) and its print (a fraction of a millimetre of emboss from the high-passed
  luminance), hence a normal map. Diffuse shading is Lambert's law with the lamp's direction *in
  the part's frame* (it turns with the part's heading relative to the lamp), normalised so that a
  flat face keeps its albedo; the specular highlight is a soft Blinn-Phong lobe of the half vector
  between the lamp and the *moving camera*, so it slides as the camera moves. It replaces the
  designs' part-frame shading (their fixed "light from the top-left", which turned with the part).
* **relief**: every part is a slab of its own thickness (``relief`` scales :data:`THICKNESS_MM`,
  3-8 mm). Its top face lies at that height (the ground truth is the top face's OBB, projected at
  that height, exact), so the side faces that face the image centre show away from it (a band of
  ``r * t / (Z - t)`` px at image radius ``r``), and the contact shadow is cast away from the lamp,
  ``t / tan(elevation)`` long.
* **instance**: two instances of a part differ in colour (per-channel gains, sd
  ``colour_jitter``), wear (abraded patches and scratches that lighten and dull the surface, amount
  ``wear``) and print registration (the print moves by up to ``print_offset`` of the part's length
  on the moulded body; the silhouette does not move).
* **defocus**: a thin lens of aperture ``defocus`` mm focused at ``focus_mm`` (default the
  nominal camera height): the blur circle is ``A * f_px * |Z - Zf| / (Zf * Z)`` px at camera
  height ``Z``, applied as a Gaussian of the same second moment (sigma = diameter / 4).
* **vignetting**: the cos^4 fall-off of the lens, scaled so the image corners are ``vignetting``
  darker than the centre.

Everything per part is precomputed when a scene is built (sprites, normal and gloss maps); a
frame adds, per part, one dot product per half-resolution sprite pixel and one small warp.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from loop_core.synth.parts import PARTS, Sprite, draw_part
from loop_core.synth.textures import smooth_noise

#: Thickness of each part's slab (mm), times ``relief``: how far its top face is above the table.
THICKNESS_MM = {"artifact_black": 6.0, "artifact_metal": 4.0, "artifact_orange": 6.0,
                "artifact_white": 5.0, "clip": 8.0, "screwdriver": 8.0, "battery_black": 8.0,
                "battery_green": 8.0, "box_brown": 8.0, "box_yellow": 6.0, "glue": 8.0,
                "pendrive": 5.0}
#: Radius of the rounded rim of each part's top face (mm): the shape part of the height map.
#: Batteries and glue are rounded across their whole width (a cylinder seen from above).
RIM_MM = {"artifact_black": 1.5, "artifact_metal": 1.0, "artifact_orange": 2.0,
          "artifact_white": 1.8, "clip": 1.5, "screwdriver": 3.0, "battery_black": 11.0,
          "battery_green": 11.0, "box_brown": 1.0, "box_yellow": 1.0, "glue": 12.0,
          "pendrive": 2.5}
AMBIENT = 0.35  # share of the light that does not come from the lamp (room, walls)


@dataclass(frozen=True)
class RealismConfig:
    """Strengths of the appearance effects (0 turns one off); see the module docstring.

    :param lighting: strength of the lamp's shading and highlight (1: physical).
    :param light_azimuth_deg: direction of the lamp seen from the table centre, table frame
        (degrees from the table's x axis, clockwise seen from above like every angle here).
    :param light_elevation_deg: height of the lamp above the horizon, seen from the table centre.
    :param light_distance_mm: distance of the lamp from the table centre.
    :param specular: gloss scale of the highlights (times each material's own gloss).
    :param shininess: Blinn-Phong exponent of the lobe (larger: smaller, sharper highlights).
    :param relief: scale of the parts' thickness (1: :data:`THICKNESS_MM`).
    :param instance: strength of the per-instance variation (1: as the three keys below say).
    :param colour_jitter: sd of the per-channel colour gain of an instance.
    :param wear: amount of wear (abraded patches, scratches) of an instance, 0..1.
    :param print_offset: largest offset of the print on the body, fraction of the part's length.
    :param defocus: lens aperture diameter in mm (0: a pinhole, no defocus).
    :param focus_mm: distance the lens is focused at (null: the nominal camera height).
    :param vignetting: relative darkening of the image corners, 0..1.
    """

    lighting: float = 0.0
    light_azimuth_deg: float = 35.0
    light_elevation_deg: float = 50.0
    light_distance_mm: float = 1200.0
    specular: float = 1.0
    shininess: float = 40.0
    relief: float = 0.0
    instance: float = 0.0
    colour_jitter: float = 0.06
    wear: float = 0.5
    print_offset: float = 0.015
    defocus: float = 0.0
    focus_mm: float | None = None
    vignetting: float = 0.0

    @property
    def active(self) -> bool:
        return any(v > 0 for v in (self.lighting, self.relief, self.instance, self.defocus,
                                   self.vignetting))

    def validate(self) -> None:
        for name in ("lighting", "relief", "instance", "defocus", "vignetting", "specular",
                     "colour_jitter", "wear", "print_offset"):
            if getattr(self, name) < 0:
                raise ValueError(f"synth.realism.{name} must be >= 0 (0 turns it off)")
        if self.vignetting >= 1:
            raise ValueError("synth.realism.vignetting must be < 1 (the corners' darkening)")
        if self.print_offset > 0.02:
            raise ValueError("synth.realism.print_offset must be <= 0.02 of the part's length "
                             "(a larger offset moves print off a real part's top face)")
        if not 5 <= self.light_elevation_deg <= 90:
            raise ValueError("synth.realism.light_elevation_deg must be in [5, 90]")

    def lamp_mm(self) -> np.ndarray:
        """The lamp's position ``(x, y, up)`` mm in the table frame (origin: table centre)."""
        az, el = np.radians(self.light_azimuth_deg), np.radians(self.light_elevation_deg)
        d = self.light_distance_mm
        return np.array([d * np.cos(el) * np.cos(az), d * np.cos(el) * np.sin(az), d * np.sin(el)])


def thickness_mm(part: int, cfg: RealismConfig) -> float:
    return cfg.relief * THICKNESS_MM[PARTS[part].name]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass
class Appearance:
    """One part instance as the realism effects see it (built by :func:`make_appearance`).

    ``sprite``: the part's sprite (lit, varied); ``alpha_u8``: its silhouette; ``thickness``
    (mm); ``wall_bgr``: albedo of its side faces; ``spec_f``, ``spec_g``, ``spec_shape``: the
    half-resolution maps of the highlight (world-frame normals and normals times each cell's
    table-mm offset from the part's centre; gloss times alpha), ``None`` without lighting;
    ``bgra_u8``: the sprite as uint8 for the per-frame warps.
    """

    sprite: Sprite
    alpha_u8: np.ndarray
    thickness: float
    wall_bgr: np.ndarray
    spec_f: np.ndarray | None = None      # (9, M) float32: n and n * (x, y) per cell
    spec_g: np.ndarray | None = None      # (M,) float32 gloss * alpha * 255
    spec_shape: tuple = (0, 0)
    print_offset_mm: tuple = (0.0, 0.0)   # where this instance's print sits on its body
    bgra_u8: np.ndarray | None = None     # (Hs, Ws, 4) premultiplied colour and alpha, uint8

    def __post_init__(self):
        self.bgra_u8 = np.clip(self.sprite.rgba + 0.5, 0, 255).astype(np.uint8)


def _height_map(p, alpha: np.ndarray, rim_mm: float, albedo: np.ndarray) -> np.ndarray:
    """Height (mm) of the top face above its rim: rounded rim from the silhouette's distance
    transform, plus a 0.15 mm emboss of the print's high-passed luminance."""
    d = cv2.distanceTransform((alpha > 127).astype(np.uint8), cv2.DIST_L2, 5)
    d = np.minimum(d, 1e4) / p.r + 0.5 / p.r  # mm from the silhouette's edge
    u = np.clip(d / max(rim_mm, 1e-3), 0, 1)
    h = rim_mm * np.sqrt(1 - (1 - u) ** 2)  # a quarter round of radius rim_mm
    lum = cv2.cvtColor(np.clip(albedo, 0, 255).astype(np.uint8), cv2.COLOR_BGR2GRAY).astype(np.float32)
    hp = lum - cv2.GaussianBlur(lum, (0, 0), max(1.0, 1.5 * p.r))
    return (h + 0.15 * hp / 64.0).astype(np.float32)


def make_appearance(part: int, px_per_mm: float, psi: float, centre_mm, cfg: RealismConfig,
                    rng: np.random.Generator | None, margin_mm: float = 1.5) -> Appearance:
    """The sprite and maps of one instance of ``part`` lying at ``(centre_mm, psi)`` (table
    frame) under ``cfg``; ``rng`` draws the instance's variation (``cfg.instance > 0``)."""
    design = PARTS[part]
    inst = cfg.instance if rng is not None else 0.0
    offset = (0.0, 0.0)
    if inst > 0 and cfg.print_offset > 0:
        a, rad = rng.uniform(0, 2 * np.pi), np.sqrt(rng.uniform()) * cfg.print_offset * inst
        offset = (rad * design.w_mm * np.cos(a), rad * design.w_mm * np.sin(a))
    p = draw_part(part, px_per_mm, offset, margin_mm)
    alpha = p._alpha
    lit = cfg.lighting > 0
    if lit:
        colour = p.albedo * (p.grain[..., None] if p.grain is not None else 1.0)
    else:
        colour = p.color
    gloss = np.full(alpha.shape, max(p.material.get("specular", 0.0), 0.06), np.float32)
    if inst > 0:
        gains = 1.0 + inst * rng.normal(0, cfg.colour_jitter, 3)
        colour = colour * gains.astype(np.float32)
        if cfg.wear > 0:
            w = inst * cfg.wear
            patches = np.clip(smooth_noise(rng, alpha.shape, 6 * px_per_mm, 3) * 2.5 - 0.8, 0, 1)
            scratch = np.zeros(alpha.shape, np.float32)
            for _ in range(int(rng.integers(2, 7))):
                x0, y0 = rng.uniform(-0.5, 0.5) * design.w_mm, rng.uniform(-0.5, 0.5) * design.h_mm
                ang, ln = rng.uniform(0, np.pi), rng.uniform(4, 18)
                a_px, b_px = p.to_px([[x0, y0], [x0 + ln * np.cos(ang), y0 + ln * np.sin(ang)]])
                cv2.line(scratch, tuple(int(v) for v in a_px), tuple(int(v) for v in b_px),
                         float(rng.uniform(0.4, 1.0)), 1, cv2.LINE_AA, 4)
            worn = np.clip(w * (0.6 * patches + scratch), 0, 0.9)
            light = 0.55 * colour + 0.45 * 200.0  # abraded: lighter, less saturated
            colour = colour * (1 - worn[..., None]) + light * worn[..., None]
            gloss *= (1 - worn)
    thick = thickness_mm(part, cfg)
    a01 = alpha.astype(np.float32) / 255.0
    mean = (colour * a01[..., None]).reshape(-1, 3).sum(0) / max(a01.sum(), 1e-6)
    spec_f = spec_g = None
    shape = (0, 0)
    if lit:
        h = _height_map(p, alpha, RIM_MM[design.name], colour)
        gx = cv2.Sobel(h, cv2.CV_32F, 1, 0, ksize=3) / 8.0 * p.r  # mm / mm
        gy = cv2.Sobel(h, cv2.CV_32F, 0, 1, ksize=3) / 8.0 * p.r
        c, s = np.cos(psi), np.sin(psi)
        nx, ny = c * -gx - s * -gy, s * -gx + c * -gy  # the part frame's normal turned by psi
        n = np.stack([nx, ny, np.ones_like(nx)], -1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        lamp = cfg.lamp_mm()
        top = np.array([centre_mm[0], centre_mm[1], thick])
        L = _unit(lamp - top)
        lam = np.clip(n @ L.astype(np.float32), 0, None)
        shade = (AMBIENT + (1 - AMBIENT) * lam / L[2])  # a flat face keeps its albedo
        shade = 1.0 + cfg.lighting * (shade - 1.0)
        colour = colour * shade[..., None]
        # half-resolution maps of the highlight
        hh, ww = alpha.shape[0] // 2, alpha.shape[1] // 2  # exact 2x2 cells (odd edge: margin)
        nh = cv2.resize(n[:2 * hh, :2 * ww].astype(np.float32), (ww, hh),
                        interpolation=cv2.INTER_AREA)
        nh /= np.linalg.norm(nh, axis=-1, keepdims=True)
        gh = cv2.resize((gloss * a01)[:2 * hh, :2 * ww], (ww, hh), interpolation=cv2.INTER_AREA)
        yy, xx = np.mgrid[0:hh, 0:ww].astype(np.float32)
        u = (xx + 0.5) * 2 / p.r - p.half[0]
        v = (yy + 0.5) * 2 / p.r - p.half[1]
        spec_n = nh.reshape(-1, 3).T
        spec_g = (gh.reshape(-1) * 255.0 * cfg.lighting * cfg.specular).astype(np.float32)
        tx, ty = (c * u - s * v).reshape(-1), (s * u + c * v).reshape(-1)  # table mm from centre
        spec_f = np.ascontiguousarray(np.concatenate([spec_n, spec_n * tx, spec_n * ty]),
                                      dtype=np.float32)
        shape = (hh, ww)
    premul = np.clip(colour, 0, 255) * a01[..., None]
    rgba = np.dstack([premul, a01 * 255.0]).astype(np.float32)
    sprite = Sprite(rgba, p.r, p.half.copy(), p.w, p.h)
    return Appearance(sprite, alpha, thick, np.clip(mean, 0, 255).astype(np.float32),
                      spec_f, spec_g, shape, print_offset_mm=offset)


def specular_maps(apps: list[Appearance], centres_up: np.ndarray, camera_mm: np.ndarray,
                  cfg: RealismConfig) -> list[np.ndarray | None]:
    """Per part, the highlight (half-resolution sprite map, uint8 grey levels, premultiplied by
    the silhouette) seen from a camera at ``camera_mm = (x, y, up)``; ``centres_up`` ``(N, 3)``
    are the parts' top-face centres.

    The half vector ``H`` is linearised over each part (exact at its centre, first order across
    it), so ``n.H`` is one 9-term dot product per map cell; the lobe is ``(1 - s (1 - n.H) /
    4)^4``, a cheap Blinn-Phong ``(n.H)^s`` (same value and slope at ``n.H = 1``)."""
    lamp = cfg.lamp_mm()
    k = cfg.shininess / 4.0
    c = np.asarray(centres_up, float)
    pts = np.concatenate([c, c + [1.0, 0, 0], c + [0, 1.0, 0]])  # centres, 1 mm along x, y
    h = _unit(_unit(lamp - pts) + _unit(camera_mm - pts)).reshape(3, len(c), 3)
    coef = (k * np.concatenate([h[0], h[1] - h[0], h[2] - h[0]], axis=1)).astype(np.float32)
    out: list[np.ndarray | None] = []
    for app, co in zip(apps, coef):
        if app.spec_f is None:
            out.append(None)
            continue
        # lobe = (1 - k (1 - n.H))^4 = (k n.H - (k - 1))^4, clipped at 0
        d = co @ app.spec_f
        d -= np.float32(k - 1)
        np.maximum(d, 0, out=d)
        d *= d
        d *= d
        d *= app.spec_g
        if d.max() < 1.0:  # no highlight on this part from here: nothing to draw
            out.append(None)
            continue
        np.minimum(d, 255, out=d)
        out.append(d.astype(np.uint8).reshape(app.spec_shape))
    return out


def wall_shade(app_centre_mm: np.ndarray, towards: np.ndarray, cfg: RealismConfig) -> float:
    """Brightness of a part's visible side faces (vertical, facing ``towards``, a horizontal
    table-frame direction): ambient plus Lambert of the lamp; 0.6 without lighting."""
    if cfg.lighting <= 0:
        return 0.6
    L = _unit(cfg.lamp_mm() - app_centre_mm)
    t = towards / max(np.linalg.norm(towards), 1e-9)
    lam = max(0.0, float(L[0] * t[0] + L[1] * t[1]))
    return AMBIENT + (1 - AMBIENT) * lam


def shadow_offset_mm(centre_mm: np.ndarray, thickness: float, cfg: RealismConfig) -> np.ndarray:
    """Where a slab of ``thickness`` at ``centre_mm`` casts its shadow: away from the lamp,
    ``thickness / tan(elevation)`` mm (the elevation seen from the part)."""
    lamp = cfg.lamp_mm()
    d = np.asarray(centre_mm[:2], float) - lamp[:2]
    horiz = max(np.linalg.norm(d), 1e-9)
    return d / horiz * thickness * horiz / lamp[2]


def defocus_sigma_px(camera_height_mm: float, focal_px: float, cfg: RealismConfig,
                     nominal_mm: float) -> float:
    """Gaussian sigma (px) of the defocus blur at a camera height (thin lens, table plane)."""
    if cfg.defocus <= 0:
        return 0.0
    zf = cfg.focus_mm if cfg.focus_mm else nominal_mm
    z = camera_height_mm
    return float(cfg.defocus * focal_px * abs(z - zf) / (zf * z) / 4.0)


def defocus(img: np.ndarray, sigma: float) -> np.ndarray:
    if sigma < 0.15:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)


def vignetting_map(width: int, height: int, focal_px: float, strength: float) -> np.ndarray | None:
    """``(H, W, 3)`` uint8 gains (255 = 1) of the cos^4 fall-off scaled to ``strength`` darker
    corners; ``None`` when off."""
    if strength <= 0:
        return None
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx + 0.5 - width / 2) ** 2 + (yy + 0.5 - height / 2) ** 2) / focal_px ** 2
    cos4 = 1.0 / (1.0 + r2) ** 2
    corner = 1.0 / (1.0 + (width ** 2 + height ** 2) / 4 / focal_px ** 2) ** 2
    g = 1.0 - strength * (1.0 - cos4) / (1.0 - corner)
    return np.repeat(np.round(g * 255)[..., None], 3, axis=2).astype(np.uint8)


def apply_vignetting(img: np.ndarray, gains: np.ndarray | None) -> np.ndarray:
    if gains is None:
        return img
    return cv2.multiply(img, gains, scale=1.0 / 255.0)


__all__ = ["RealismConfig", "Appearance", "make_appearance", "specular_maps", "wall_shade",
           "shadow_offset_mm", "defocus_sigma_px", "defocus", "vignetting_map",
           "apply_vignetting", "THICKNESS_MM", "RIM_MM"]
