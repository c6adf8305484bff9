"""Synthetic NIR images with ground truth, for tests, benchmarks and demos.

Three scenes, all greyscale uint8 images of ``camera.image_size`` (default 2592×2048):

* :func:`render_belt_frame` — the belt with coal and gangue lumps (irregular outlines,
  60–200 mm equivalent diameter, lumps cut by the image edge), motion blur at belt speed,
  optical blur, sensor noise and lens distortion. Ground truth: per lump the class, the outline
  in the (distorted) image, its exact centroid and area, whether the image edge cuts it, and a
  label image.
* :func:`render_charuco_view` — a ChArUco board in a known pose; truth = projected corners.
* :func:`render_round_targets` — dark round targets lying on the belt; truth = projected
  centres and the centroids of the projected discs.

Appearance model (an assumption of this renderer, not a measured fact): the belt is a light,
matte grey in NIR (level ≈ 180), both materials are darker. Coal is darker on average and glossy
(small bright glints on a fine-grained surface); gangue is lighter on average and matte with a
coarser grain. The grey ranges overlap (coal 35–95, gangue 70–125), so brightness alone does
not separate them.

Conditions met on real belts (all off in the default :class:`Appearance`; :func:`conditions`
gives named sets): uneven light — a linear illumination gradient and vignetting, one fixed
multiplicative field of the camera and lamps (it multiplies belt and lumps alike, so a
background model learned from belt frames can remove it); a dark belt with dark coal near its
grey and gangue lighter than it (both polarities in one frame); specular glints on the belt
(small, saturated) and on coal; textured lumps (bright veins that come close to the belt's grey,
so one lump may fall apart into fragments); touching lumps (``touching_fraction`` of
:func:`render_belt_frame`: pairs whose outlines come within 0–1 px of each other, never
overlapping, so every lump's outline, centroid and mask stay exact).

Geometry: points are given in belt coordinates (docs/spec.md §1 frame C, mm); a lump is a flat outline
at its silhouette height (0.35 × its size) above the belt. Image coordinates follow OpenCV:
the centre of pixel (0, 0) is at (0, 0). Distortion is applied to the geometry exactly
(outline vertices and board rays go through the lens model); textures are image-space.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from kinematics.frozen import frozen
from perception.camera import Camera, belt_to_camera_points, demo_camera, looking_down

COAL, GANGUE = "coal", "gangue"


@dataclass
class Appearance:
    """Grey levels (0–255), blur, noise and motion of a rendered belt frame."""

    belt_level: float = 180.0
    belt_mottle: float = 4.0          # std of the belt's low-frequency shading (flat-fielded light)
    belt_grain: float = 3.0           # std of the belt's fine texture
    coal_level: tuple[float, float] = (35.0, 95.0)     # per-lump mean grey, uniform range
    gangue_level: tuple[float, float] = (70.0, 125.0)
    lump_shading: float = 8.0         # low-frequency shading on a lump (std)
    coal_grain: float = 4.0           # fine texture std on coal
    coal_glint_density: tuple[float, float] = (0.004, 0.02)   # fraction of pixels that glint
    coal_glint_amplitude: tuple[float, float] = (50.0, 110.0)
    gangue_grain: tuple[float, float] = (5.0, 12.0)     # coarse grain std on gangue
    optical_sigma_px: float = 0.8     # Gaussian point-spread function
    noise_sigma: float = 2.0          # sensor noise (grey levels)
    belt_speed_mm_s: float = 500.0    # docs/spec.md §7
    exposure_ms: float = 1.0          # motion blur = speed × exposure along +u
    # conditions of real belts (0 = off)
    illumination_gradient: float = 0.0    # light changes by this fraction across the image
    illumination_direction_deg: float = 0.0   # direction of increasing light (0 = +u)
    vignetting: float = 0.0           # fraction of light lost in the image corners (r² law)
    belt_glints: float = 0.0          # mean number of specular glints on the belt per frame
    textured_fraction: float = 0.0    # fraction of lumps with bright veins
    vein_depth: tuple[float, float] = (0.6, 0.9)   # veins go this fraction of the way to the belt
    # a plant's belt and light beyond the named sets (off by default; studies.bench.frame_sweep)
    light_gain: float = 1.0           # this frame's light, relative (lamp flicker, a lamp change)
    flicker_rows: float = 0.0         # rolling-shutter bands of a 50 Hz lamp: relative amplitude
    flicker_period_px: float = 600.0  # ... and their period in image rows (phase random per frame)
    belt_seams: int = 0               # dark splice seams / marks across the belt, per frame
    belt_streaks: int = 0             # water or dust streaks along the belt (the same every frame)
    streak_seed: int = 7              # where the streaks lie
    belt_edge_mm: float = 0.0         # > 0: the belt ends at |Y| = this; the conveyor frame beyond
    frame_level: float = 60.0         # grey of the conveyor's frame beyond the belt's edge
    belt_sway_mm: float = 0.0         # the belt runs off-centre by up to this, frame by frame


@dataclass
class LumpTruth:
    """Ground truth of one lump. Pixel quantities refer to the distorted image."""

    index: int
    cls: str                          # "coal" or "gangue"
    centre_belt_mm: tuple[float, float]
    height_mm: float                  # height of the outline above the belt
    diameter_mm: float                # equivalent diameter sqrt(4A/π) of the outline
    polygon_px: np.ndarray            # (M, 2) outline in pixels
    centroid_px: tuple[float, float]  # centroid of the whole outline (exact, polygon formula)
    area_px: float                    # area of the whole outline, px²
    cut: bool                         # True if the image edge cuts the lump
    visible: bool                     # False if the lump lies wholly outside the image
    touching: int | None = None       # index of the lump it touches (touching pairs)
    textured: bool = False            # drawn with bright veins


@dataclass
class BeltFrame:
    """A rendered belt image, ``labels`` (H, W) int16 = lump index + 1 (0 = belt)."""

    image: np.ndarray
    lumps: list[LumpTruth]
    labels: np.ndarray
    camera: Camera
    camera_to_belt: np.ndarray
    appearance: Appearance
    motion_blur_px: float
    colour: np.ndarray | None = None   # (H, W, 3) uint8 BGR when rendered with ``colour=``

    @property
    def complete_lumps(self) -> list[LumpTruth]:
        return [t for t in self.lumps if t.visible and not t.cut]


# ---------------------------------------------------------------------------- helpers

def polygon_area_centroid(polygon: np.ndarray) -> tuple[float, float, float]:
    """Area (px², positive) and centroid (u, v) of a simple polygon (M, 2)."""
    x, y = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = cross.sum() / 2.0
    cu = ((x + x1) @ cross) / (6.0 * area)
    cv = ((y + y1) @ cross) / (6.0 * area)
    return abs(area), float(cu), float(cv)


def smooth_noise(shape: tuple[int, int], scale_px: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, roughly unit-std random field (float32, ``shape``) with features ≈ scale_px."""
    import cv2
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / scale_px)) + 1), max(2, int(np.ceil(w / scale_px)) + 1)
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    field_ = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    std = float(field_.std()) or 1.0
    return (field_ - field_.mean()) / std


def white_noise(shape: tuple[int, int], sigma: float, rng: np.random.Generator) -> np.ndarray:
    return (rng.standard_normal(shape, dtype=np.float32) * np.float32(sigma))


def motion_kernel(length_px: float, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Separable kernels (kx, ky): box of ``length_px`` along u (centred, fractional ends)
    convolved with a Gaussian PSF of ``sigma_px``; ky is the Gaussian alone."""
    radius = max(1, int(np.ceil(3 * sigma_px)))
    t = np.arange(-radius, radius + 1, dtype=float)
    gauss = np.exp(-0.5 * (t / max(sigma_px, 1e-6)) ** 2)
    gauss /= gauss.sum()
    if length_px <= 1.0:
        box = np.array([1.0])
    else:
        half = length_px / 2.0
        n = int(np.ceil(half - 0.5))
        box = np.ones(2 * n + 1)
        box[0] = box[-1] = half - (n - 0.5)   # fractional end pixels
        box /= box.sum()
    kx = np.convolve(gauss, box)
    return kx.astype(np.float32), gauss.astype(np.float32)


def lump_outline_mm(diameter_mm: float, rng: np.random.Generator, n_vertices: int = 360
                    ) -> np.ndarray:
    """An irregular, star-shaped outline (n, 2) mm centred at its centroid, equivalent
    diameter ``diameter_mm`` (random harmonics, elongation and rotation)."""
    theta = np.linspace(0.0, 2 * np.pi, n_vertices, endpoint=False)
    r = np.ones_like(theta)
    for k in range(2, 9):
        r += rng.uniform(0.0, 0.16 / k ** 0.8) * np.cos(k * theta + rng.uniform(0, 2 * np.pi))
    xy = np.stack([r * np.cos(theta) * rng.uniform(1.0, 1.5), r * np.sin(theta)], axis=1)
    a = rng.uniform(0, np.pi)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    xy = xy @ rot.T
    area, cx, cy = polygon_area_centroid(xy)
    xy -= [cx, cy]
    return xy * (diameter_mm / 2.0) / np.sqrt(area / np.pi)


def _fill_polygon(mask: np.ndarray, polygon_px: np.ndarray, offset=(0, 0), value: int = 1):
    """Fill ``polygon_px`` (M, 2) into ``mask`` at 1/256 px vertex precision (binary)."""
    import cv2
    shift = 8
    pts = np.round((polygon_px - np.asarray(offset, float)) * (1 << shift)).astype(np.int32)
    cv2.fillPoly(mask, [pts], value, lineType=cv2.LINE_8, shift=shift)


def polygon_coverage(polygon_px: np.ndarray, shape: tuple[int, int], offset=(0, 0),
                     supersample: int = 4) -> np.ndarray:
    """Fraction of each pixel covered by the polygon, float32 ``shape``, by filling it at
    ``supersample``× resolution and averaging. ``fillPoly`` includes every pixel an edge
    touches: at 1× that is a ≈ 0.5 px dilation (it moved centroids by a few 0.01 px), at 4×
    ≈ 0.125 px."""
    import cv2
    f = supersample
    h, w = shape
    big = np.zeros((h * f, w * f), np.uint8)
    # pixel centre u (image) ↔ sub-pixel centre (u + 0.5)·f − 0.5 (supersampled)
    _fill_polygon(big, (polygon_px - np.asarray(offset, float) + 0.5) * f - 0.5, value=255)
    return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def _lump_texture(cls: str, shape: tuple[int, int], look: Appearance,
                  rng: np.random.Generator, textured: bool = False) -> np.ndarray:
    """Grey levels (float32, ``shape``) of a lump's surface before blur and noise. A
    ``textured`` lump gets bright veins (thresholded smooth noise, ≈ 15 % of its surface) that
    go ``look.vein_depth`` of the way from its level to the belt's."""
    import cv2
    level = rng.uniform(*(look.coal_level if cls == COAL else look.gangue_level))
    tex = np.full(shape, level, np.float32)
    tex += look.lump_shading * smooth_noise(shape, 60.0, rng)
    if cls == COAL:
        tex += white_noise(shape, look.coal_grain, rng)
        density = rng.uniform(*look.coal_glint_density)
        glints = (rng.random(shape, dtype=np.float32) < density).astype(np.float32)
        glints = cv2.GaussianBlur(glints, (0, 0), 0.7)      # peak of a blurred impulse: 1/(2πσ²)
        tex += glints * np.float32(rng.uniform(*look.coal_glint_amplitude) * 2 * np.pi * 0.7 ** 2)
    else:
        grain = cv2.GaussianBlur(rng.standard_normal(shape, dtype=np.float32), (0, 0), 1.5)
        grain /= float(grain.std()) or 1.0
        tex += grain * np.float32(rng.uniform(*look.gangue_grain))
    if textured:
        veins = np.abs(smooth_noise(shape, 25.0, rng)) < 0.19      # ≈ 15 % of the surface
        depth = rng.uniform(*look.vein_depth) * (look.belt_level - level)
        tex += veins.astype(np.float32) * np.float32(depth)
    return tex


def illumination_field(shape: tuple[int, int], look: Appearance) -> np.ndarray | None:
    """Relative light (float32, ``shape``, ≈ 1 at the image centre) of the lamps and lens:
    a linear gradient along ``illumination_direction_deg`` (± half of
    ``illumination_gradient`` at the image edges) times vignetting (1 − ``vignetting`` ·
    (r / r_corner)²). None when both are off. Fixed for a camera: it does not move with the
    belt. Cached: do not modify the result."""
    if not look.illumination_gradient and not look.vignetting:
        return None
    return _illumination(tuple(shape), look.illumination_gradient,
                         look.illumination_direction_deg, look.vignetting)


@lru_cache(maxsize=4)
def _illumination(shape: tuple[int, int], gradient: float, direction_deg: float,
                  vignetting: float) -> np.ndarray:
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    x, y = (u - (w - 1) / 2) / w, (v - (h - 1) / 2) / h
    a = np.deg2rad(direction_deg)
    field_ = 1.0 + gradient * (np.cos(a) * x + np.sin(a) * y)
    field_ *= 1.0 - vignetting * (x ** 2 + y ** 2) / 0.5
    return frozen(field_.astype(np.float32))


def frame_light(shape: tuple[int, int], look: Appearance, rng: np.random.Generator
                ) -> np.ndarray | None:
    """This frame's relative light (float32, ``shape``) or None: :func:`illumination_field`
    times ``light_gain`` times the rolling-shutter bands of a flickering lamp (1 +
    ``flicker_rows`` · sin, period ``flicker_period_px`` rows, random phase)."""
    light = illumination_field(shape, look)
    if look.light_gain == 1.0 and not look.flicker_rows:
        return light
    light = np.ones(shape, np.float32) if light is None else light.copy()
    light *= np.float32(look.light_gain)
    if look.flicker_rows:
        rows = np.arange(shape[0], dtype=np.float32)
        phase = rng.uniform(0, 2 * np.pi)
        band = 1.0 + look.flicker_rows * np.sin(2 * np.pi * rows / look.flicker_period_px + phase)
        light *= band.astype(np.float32)[:, None]
    return light


def _belt_edge_rows(scene: "_Scene", y_mm: float) -> np.ndarray:
    """Image row (float, per column) of the belt line Y = ``y_mm`` (through the lens)."""
    w, _ = scene.camera.image_size
    half = (w / 2) / scene.camera.fx * abs(scene.camera_to_belt[2, 3]) * 1.6
    x = np.linspace(-half, half, 400)
    uv = scene.camera.project(belt_to_camera_points(
        np.column_stack([x, np.full(x.size, y_mm), np.zeros(x.size)]), scene.camera_to_belt))
    order = np.argsort(uv[:, 0])
    return np.interp(np.arange(w), uv[order, 0], uv[order, 1])


def add_belt_marks(img: np.ndarray, look: Appearance, scene: "_Scene",
                   rng: np.random.Generator) -> None:
    """In place, on the belt's grey before the lumps: seams across the belt (dark lines
    2–6 px wide at random u, 15–30 % darker; they move with the belt), streaks along it
    (bands 4–40 px wide at rows fixed by ``streak_seed``, ± 6–12 %, soft edges) and, with
    ``belt_edge_mm``, the conveyor's frame beyond the belt's edges (grey ``frame_level``;
    the belt off-centre by up to ``belt_sway_mm``)."""
    import cv2
    h, w = img.shape
    for _ in range(look.belt_seams):
        u, width = rng.uniform(0, w), rng.uniform(2, 6)
        cols = np.arange(w, dtype=np.float32)
        profile = np.clip(width / 2 + 0.5 - np.abs(cols - u), 0, 1)
        img *= (1.0 - rng.uniform(0.15, 0.3) * profile)[None, :].astype(np.float32)
    if look.belt_streaks:
        srng = np.random.default_rng(look.streak_seed)
        rows = np.arange(h, dtype=np.float32)
        field_ = np.ones(h, np.float32)
        for _ in range(look.belt_streaks):
            v, width = srng.uniform(0, h), srng.uniform(4, 40)
            amp = srng.choice([-1.0, 1.0]) * srng.uniform(0.06, 0.12)
            field_ += (amp * np.exp(-0.5 * ((rows - v) / (width / 2.5)) ** 2)).astype(np.float32)
        img *= field_[:, None]
    if look.belt_edge_mm:
        sway = rng.uniform(-look.belt_sway_mm, look.belt_sway_mm) if look.belt_sway_mm else 0.0
        top = _belt_edge_rows(scene, look.belt_edge_mm + sway)      # +Y is up in the image
        bottom = _belt_edge_rows(scene, -look.belt_edge_mm + sway)
        v = np.arange(h, dtype=np.float32)[:, None]
        # the belt's share of each pixel (a straight edge, 1 px wide)
        on_belt = np.clip(v - top[None, :] + 0.5, 0, 1) * np.clip(bottom[None, :] - v + 0.5, 0, 1)
        frame = np.float32(look.frame_level) + np.float32(look.belt_grain) * white_noise(
            (h, w), 1.0, rng)
        img += (1.0 - on_belt.astype(np.float32)) * (frame - img)
        cv2.max(img, 0.0, dst=img)


def add_belt_glints(img: np.ndarray, labels: np.ndarray, look: Appearance,
                    rng: np.random.Generator) -> None:
    """Specular glints on the belt (not on lumps): Poisson(``belt_glints``) small saturated
    spots, 2–6 px across, some smeared to 30 px (wet streaks). In place, after the light."""
    import cv2
    h, w = img.shape
    for _ in range(rng.poisson(look.belt_glints)):
        u, v = int(rng.integers(0, w)), int(rng.integers(0, h))
        if labels[v, u]:
            continue
        axes = (int(rng.uniform(1, 15)), int(rng.uniform(1, 3)))
        spot = np.zeros((41, 41), np.float32)
        cv2.ellipse(spot, (20, 20), axes, rng.uniform(0, 180), 0, 360, 1.0, -1)
        x0, y0 = u - 20, v - 20
        sx0, sy0 = max(0, -x0), max(0, -y0)
        x0, y0 = max(0, x0), max(0, y0)
        x1, y1 = min(w, u + 21), min(h, v + 21)
        roi = img[y0:y1, x0:x1]
        roi += spot[sy0:sy0 + y1 - y0, sx0:sx0 + x1 - x0] * (255.0 - roi) * np.float32(0.9)


def conditions(name: str) -> Appearance:
    """Named sets of conditions: ``"default"`` (the issue-6 renderer), ``"uneven"`` (light
    belt, 35 % light gradient, 30 % vignetting, belt glints, a third of the lumps veined) and
    ``"dark"`` (the same light on a dark belt, grey 80: coal 35–55 below it, gangue
    105–150 above it; belt mottle, grain and lump shading scaled down with the grey, as
    reflectance variations are)."""
    uneven = dict(illumination_gradient=0.35, illumination_direction_deg=30.0, vignetting=0.3,
                  belt_glints=6.0, textured_fraction=0.33)
    if name == "default":
        return Appearance()
    if name == "uneven":
        return Appearance(**uneven)
    if name == "dark":
        return Appearance(belt_level=80.0, belt_mottle=1.8, belt_grain=1.6, lump_shading=5.0,
                          coal_level=(35.0, 55.0), gangue_level=(105.0, 150.0),
                          coal_glint_amplitude=(60.0, 140.0), **uneven)
    raise ValueError(f"unknown conditions {name!r}: default, uneven or dark")


CONDITIONS = ("default", "uneven", "dark")


def belt_background(shape: tuple[int, int], look: Appearance, rng: np.random.Generator
                    ) -> np.ndarray:
    """Belt surface grey levels (float32, ``shape``): level + mottling + fine grain."""
    bg = np.full(shape, look.belt_level, np.float32)
    bg += look.belt_mottle * smooth_noise(shape, 150.0, rng)
    bg += white_noise(shape, look.belt_grain, rng)
    return bg


def finish_image(img: np.ndarray, look: Appearance, motion_px: float, rng: np.random.Generator
            ) -> np.ndarray:
    """Blur (optics + motion), add sensor noise, quantise to uint8."""
    import cv2
    kx, ky = motion_kernel(motion_px, look.optical_sigma_px)
    out = cv2.sepFilter2D(img, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT)
    out += white_noise(out.shape, look.noise_sigma, rng)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def motion_blur_px(camera: Camera, camera_to_belt: np.ndarray, look: Appearance) -> float:
    """Blur length in px: belt travel during the exposure at the belt-plane scale."""
    distance = abs(camera_to_belt[2, 3])
    return look.belt_speed_mm_s * look.exposure_ms * 1e-3 * camera.fx / distance


# ---------------------------------------------------------------------------- belt frames

def _segment_distances(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance (N,) from each of ``points`` (N, 2) to the closed polygon (M, 2)'s outline."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    t = ((points[:, None, :] - a) * ab).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12)
    closest = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.sqrt(((points[:, None, :] - closest) ** 2).sum(-1)).min(axis=1)


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Crossing-number test: which of ``points`` (N, 2) lie inside ``polygon`` (M, 2)."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    xc = x0 + (y - y0) * (x1 - x0) / np.where(y1 == y0, 1e-12, y1 - y0)
    return (crosses & (x < xc)).sum(axis=1) % 2 == 1


def polygon_gap_px(p: np.ndarray, q: np.ndarray) -> float:
    """Smallest distance between two polygon outlines (M, 2), px; −1 if they overlap."""
    lo = np.maximum(p.min(axis=0), q.min(axis=0)) - 50.0
    hi = np.minimum(p.max(axis=0), q.max(axis=0)) + 50.0
    near_p, near_q = [x[((x >= lo) & (x <= hi)).all(axis=1)] for x in (p, q)]
    if not len(near_p) or not len(near_q):
        return 50.0                              # far apart: the exact figure does not matter
    if _inside(near_p, q).any() or _inside(near_q, p).any():
        return -1.0
    return float(min(_segment_distances(near_p, q).min(), _segment_distances(near_q, p).min()))


@dataclass
class _Scene:
    """What :func:`render_belt_frame` needs to project a lump outline."""

    camera: Camera
    camera_to_belt: np.ndarray

    def project(self, outline_mm: np.ndarray, x: float, y: float, height: float) -> np.ndarray:
        pts = np.column_stack([outline_mm[:, 0] + x, outline_mm[:, 1] + y,
                               np.full(len(outline_mm), height)])
        return self.camera.project(belt_to_camera_points(pts, self.camera_to_belt))


def place_touching(scene: _Scene, outline_mm: np.ndarray, height: float,
                   partner: "LumpTruth", rng: np.random.Generator,
                   contact_px: tuple[float, float] = (0.0, 1.0)) -> tuple[float, float] | None:
    """Belt position (x, y) mm that puts ``outline_mm`` next to ``partner`` with its outline
    ``contact_px`` from the partner's (bisection along a random direction), or None."""
    target = rng.uniform(*contact_px)
    a = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(a), np.sin(a)])
    cx, cy = partner.centre_belt_mm
    r = float(np.hypot(outline_mm[:, 0], outline_mm[:, 1]).max())
    lo, hi = 0.0, r + partner.diameter_mm * 1.5
    gap = None
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        poly = scene.project(outline_mm, cx + mid * d[0], cy + mid * d[1], height)
        gap = polygon_gap_px(poly, partner.polygon_px)
        if gap < target:
            lo = mid
        else:
            hi = mid
        if gap >= 0 and abs(gap - target) < 0.05:
            break
    if gap is None or gap < 0:
        return None
    return float(cx + hi * d[0]), float(cy + hi * d[1])


def _lump_truth(scene: _Scene, index: int, cls: str, outline: np.ndarray, x: float, y: float,
                d: float, size: tuple[int, int]) -> LumpTruth:
    w, h = size
    height = 0.35 * d
    poly = scene.project(outline, x, y, height)
    area, cu, cv = polygon_area_centroid(poly)
    inside = ((poly[:, 0] >= -0.5) & (poly[:, 0] <= w - 0.5)
              & (poly[:, 1] >= -0.5) & (poly[:, 1] <= h - 0.5))
    visible = bool(inside.any()) or (-0.5 <= cu <= w - 0.5 and -0.5 <= cv <= h - 0.5)
    return LumpTruth(index, cls, (float(x), float(y)), float(height), float(d), poly, (cu, cv),
                     area, cut=not bool(inside.all()), visible=visible)


def _clear_of(t: LumpTruth, others: list[LumpTruth], gap_px: float, skip: int | None = None
              ) -> bool:
    """True if ``t``'s bounding circle keeps ``gap_px`` from every other lump's."""
    r = float(np.hypot(*(t.polygon_px - t.centroid_px).T).max())
    for o in others:
        if o.index == skip:
            continue
        ro = float(np.hypot(*(o.polygon_px - o.centroid_px).T).max())
        if np.hypot(t.centroid_px[0] - o.centroid_px[0],
                    t.centroid_px[1] - o.centroid_px[1]) < r + ro + gap_px:
            return False
    return True


def place_lumps(scene: _Scene, n_lumps: int, rng: np.random.Generator, *,
                gangue_fraction: float, size_range_mm: tuple[float, float],
                belt_half_width_mm: float, gap_px: float, touching_fraction: float,
                textured_fraction: float) -> list[LumpTruth]:
    """Lump outlines and positions of one frame (see :func:`render_belt_frame`)."""
    w, h = scene.camera.image_size
    half_fov_x = (w / 2) / scene.camera.fx * abs(scene.camera_to_belt[2, 3])
    lumps: list[LumpTruth] = []
    attempts = 0
    while len(lumps) < n_lumps and attempts < 40 * n_lumps:
        attempts += 1
        d = rng.uniform(*size_range_mm)
        outline = lump_outline_mm(d, rng)
        cls = GANGUE if rng.random() < gangue_fraction else COAL
        singles = [t for t in lumps if t.touching is None and t.visible and not t.cut]
        partner = None
        if singles and rng.random() < touching_fraction:
            partner = singles[int(rng.integers(len(singles)))]
            xy = place_touching(scene, outline, 0.35 * d, partner, rng)
            if xy is None:
                continue
            x, y = xy
        else:
            r_max = float(np.hypot(outline[:, 0], outline[:, 1]).max())
            x = rng.uniform(-half_fov_x - 200.0, half_fov_x + 200.0)
            y_lim = max(0.0, belt_half_width_mm - r_max)
            y = rng.uniform(-y_lim, y_lim)
        t = _lump_truth(scene, len(lumps), cls, outline, x, y, d, (w, h))
        if abs(y) + float(np.hypot(*outline.T).max()) > belt_half_width_mm + 1e-9 and partner:
            continue
        if not _clear_of(t, lumps, gap_px, skip=None if partner is None else partner.index):
            continue
        if partner is not None:
            if t.cut or not t.visible:
                continue
            t.touching, partner.touching = partner.index, t.index
        t.textured = bool(rng.random() < textured_fraction)
        lumps.append(t)
    return lumps


def render_belt_frame(seed: int | np.random.Generator = 0, n_lumps: int = 8, *,
                      camera: Camera | None = None, camera_to_belt: np.ndarray | None = None,
                      appearance: Appearance | None = None, gangue_fraction: float = 0.5,
                      size_range_mm: tuple[float, float] = (60.0, 200.0),
                      belt_half_width_mm: float = 250.0, gap_px: float = 12.0,
                      touching_fraction: float = 0.0, colour: "ColourLook | None" = None
                      ) -> BeltFrame:
    """Render one belt frame with up to ``n_lumps`` lumps.

    Lump centres are drawn uniformly over the belt width (``|y| ≤ belt_half_width_mm − r``) and
    along the belt over the field of view extended by 200 mm each way, so some lumps are cut by
    the left and right image edges. Placement is by rejection: a lump whose projected outline
    comes within ``gap_px`` of another is dropped, so fewer than ``n_lumps`` may appear. With
    ``touching_fraction`` > 0 that share of the lumps is instead placed touching a complete
    lump that has no partner yet (outlines 0–1 px apart, see :func:`place_touching`); the
    pair keeps ``gap_px`` from every other lump.

    With ``colour`` (a :class:`ColourLook`) the frame also gets ``colour``, a BGR image of
    the same scene (:func:`colourise`); ``image`` stays exactly the grey frame rendered
    without it (the colour draws come after every grey one).
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    camera = camera or demo_camera()
    camera_to_belt = looking_down() if camera_to_belt is None else np.asarray(camera_to_belt)
    look = appearance or Appearance()
    w, h = camera.image_size
    lumps = place_lumps(_Scene(camera, camera_to_belt), n_lumps, rng,
                        gangue_fraction=gangue_fraction, size_range_mm=size_range_mm,
                        belt_half_width_mm=belt_half_width_mm, gap_px=gap_px,
                        touching_fraction=touching_fraction,
                        textured_fraction=look.textured_fraction)
    img = belt_background((h, w), look, rng)
    if look.belt_seams or look.belt_streaks or look.belt_edge_mm:
        add_belt_marks(img, look, _Scene(camera, camera_to_belt), rng)
    labels = np.zeros((h, w), np.int16)
    covers: list[tuple[LumpTruth, int, int, np.ndarray]] = []
    for t in lumps:
        if not t.visible:
            continue
        x0 = max(0, int(np.floor(t.polygon_px[:, 0].min())) - 1)
        y0 = max(0, int(np.floor(t.polygon_px[:, 1].min())) - 1)
        x1 = min(w, int(np.ceil(t.polygon_px[:, 0].max())) + 2)
        y1 = min(h, int(np.ceil(t.polygon_px[:, 1].max())) + 2)
        if x1 <= x0 or y1 <= y0:
            continue
        cover = polygon_coverage(t.polygon_px, (y1 - y0, x1 - x0), (x0, y0))
        tex = _lump_texture(t.cls, cover.shape, look, rng, t.textured)
        roi = img[y0:y1, x0:x1]
        roi += cover * (tex - roi)
        labels[y0:y1, x0:x1][cover > 0.5] = t.index + 1
        if colour is not None:
            covers.append((t, x0, y0, cover))
    light = frame_light((h, w), look, rng)
    if light is not None:
        img *= light
    if look.belt_glints:
        add_belt_glints(img, labels, look, rng)
    blur = motion_blur_px(camera, camera_to_belt, look)
    image = finish_image(img, look, blur, rng)
    bgr = None if colour is None else colourise(image, covers, colour, look, blur, rng)
    return BeltFrame(image, lumps, labels, camera, camera_to_belt, look, blur, bgr)


def render_empty_belt(seed: int | np.random.Generator = 0, *, camera: Camera | None = None,
                      appearance: Appearance | None = None, colour: "ColourLook | None" = None
                      ) -> np.ndarray:
    """A frame of the empty belt (same light, glints, blur and noise as belt frames); BGR
    (H, W, 3) with ``colour``, else grey."""
    frame = render_belt_frame(seed, 0, camera=camera, appearance=appearance, colour=colour)
    return frame.image if colour is None else frame.colour


# ---------------------------------------------------------------------------- colour

LUMA_RGB = np.array([0.299, 0.587, 0.114])    # ITU-R BT.601, what cv2 BGR2GRAY uses


@dataclass
class ColourLook:
    """Colour of a rendered belt frame (an assumption of this renderer, like the grey levels).

    Colours are chromaticities (R, G, B): a pixel's channel = its grey level × that factor,
    scaled so that the BT.601 luma of the factors is 1 (the grey of the scene is unchanged).
    Coal is near neutral and slightly cool; gangue (sandstone, iron-stained shale) is brown,
    with a wider spread from lump to lump; the belt is blue-grey. Every frame has its own
    white balance (camera auto white balance, lamp colour drifting): R and B gains uniform in
    1 ± ``white_balance``.
    """

    belt: tuple[float, float, float] = (0.88, 1.03, 1.12)
    coal: tuple[float, float, float] = (0.97, 1.0, 1.06)
    coal_spread: float = 0.03         # per-lump std of each channel factor
    gangue: tuple[float, float, float] = (1.16, 0.98, 0.80)
    gangue_spread: float = 0.06
    mottle: float = 0.02              # within-lump variation of each factor (std, smooth)
    white_balance: float = 0.12
    chroma_noise: float = 1.5         # independent sensor noise per channel (grey levels)


def chromaticity(rgb) -> np.ndarray:
    """``rgb`` factors scaled to luma 1 (float32 (3,), R, G, B)."""
    rgb = np.maximum(np.asarray(rgb, float), 0.05)
    return (rgb / float(LUMA_RGB @ rgb)).astype(np.float32)


def colourise(grey: np.ndarray, covers, clook: ColourLook, look: Appearance, motion_px: float,
              rng: np.random.Generator) -> np.ndarray:
    """The BGR (H, W, 3) uint8 image of a rendered grey frame: a field of chromaticities (the
    belt's, each lump's over its coverage ``covers`` = [(truth, x0, y0, coverage)]) blurred
    like the scene, times ``grey``, times the frame's white balance, plus channel noise."""
    import cv2
    h, w = grey.shape
    field_ = np.empty((h, w, 3), np.float32)
    field_[:] = chromaticity(clook.belt)
    for t, x0, y0, cover in covers:
        mean, spread = ((clook.coal, clook.coal_spread) if t.cls == COAL
                        else (clook.gangue, clook.gangue_spread))
        c = chromaticity(np.asarray(mean) + spread * rng.standard_normal(3))
        tex = np.empty(cover.shape + (3,), np.float32)
        for k in range(3):
            tex[..., k] = c[k] + clook.mottle * smooth_noise(cover.shape, 40.0, rng)
        roi = field_[y0:y0 + cover.shape[0], x0:x0 + cover.shape[1]]
        roi += cover[..., None] * (tex - roi)
    kx, ky = motion_kernel(motion_px, look.optical_sigma_px)
    field_ = cv2.sepFilter2D(field_, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT)
    gains = np.array([1.0, 1.0, 1.0], np.float32)
    gains[[0, 2]] += rng.uniform(-clook.white_balance, clook.white_balance, 2)
    out = grey.astype(np.float32)[..., None] * field_ * gains
    out += white_noise(out.shape, clook.chroma_noise, rng)
    return np.clip(np.rint(out[..., ::-1]), 0, 255).astype(np.uint8)     # RGB → BGR


def colour_scene(name: str) -> tuple[Appearance, ColourLook]:
    """Named colour scenes: ``"colour"`` (the ``"uneven"`` light and lumps in colour) and
    ``"overlap"`` (coal and gangue of the same grey, 50–95, and alike in texture — dull
    coal with few glints, fine-grained gangue — so only their colour tells them apart, as
    with some shales and sandstones)."""
    if name == "colour":
        return conditions("uneven"), ColourLook()
    if name == "overlap":
        look = Appearance(coal_level=(50.0, 95.0), gangue_level=(50.0, 95.0),
                          coal_glint_density=(0.0, 0.004), gangue_grain=(4.0, 7.0),
                          illumination_gradient=0.35, illumination_direction_deg=30.0,
                          vignetting=0.3)
        return look, ColourLook()
    raise ValueError(f"unknown colour scene {name!r}: colour or overlap")


COLOUR_SCENES = ("colour", "overlap")


# ---------------------------------------------------------------------------- round targets

@dataclass
class RoundTargetTruth:
    target: str
    belt_xyz_mm: tuple[float, float, float]
    diameter_mm: float
    centre_px: tuple[float, float]     # projection of the disc centre
    centroid_px: tuple[float, float]   # centroid of the projected disc (differs by perspective)


def render_round_targets(targets: list[tuple[str, float, float, float, float]], seed=0, *,
                         camera: Camera | None = None, camera_to_belt: np.ndarray | None = None,
                         appearance: Appearance | None = None, target_level: float = 25.0
                         ) -> tuple[np.ndarray, list[RoundTargetTruth]]:
    """Dark discs on the belt. ``targets`` = [(id, x_mm, y_mm, height_mm, diameter_mm)] in
    belt coordinates (the disc lies parallel to the belt at ``height_mm``). The belt is still
    while they are seen (no motion blur). Returns the image (H, W) uint8 and the truth."""
    rng = np.random.default_rng(seed)
    camera = camera or demo_camera()
    camera_to_belt = looking_down() if camera_to_belt is None else np.asarray(camera_to_belt)
    look = appearance or Appearance()
    w, h = camera.image_size
    img = belt_background((h, w), look, rng)
    truth = []
    theta = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    for tid, x, y, z, d in targets:
        pts = np.column_stack([x + d / 2 * np.cos(theta), y + d / 2 * np.sin(theta),
                               np.full(theta.size, z)])
        poly = camera.project(belt_to_camera_points(pts, camera_to_belt))
        centre = camera.project(belt_to_camera_points([[x, y, z]], camera_to_belt))[0]
        _, cu, cv = polygon_area_centroid(poly)
        x0, y0 = max(0, int(poly[:, 0].min()) - 2), max(0, int(poly[:, 1].min()) - 2)
        x1, y1 = min(w, int(poly[:, 0].max()) + 3), min(h, int(poly[:, 1].max()) + 3)
        if x1 > x0 and y1 > y0:
            cover = polygon_coverage(poly, (y1 - y0, x1 - x0), (x0, y0))
            roi = img[y0:y1, x0:x1]
            roi += cover * (target_level + white_noise(cover.shape, 2.0, rng) - roi)
        truth.append(RoundTargetTruth(tid, (x, y, z), d, (float(centre[0]), float(centre[1])),
                                      (cu, cv)))
    return finish_image(img, look, 0.0, rng), truth


# ---------------------------------------------------------------------------- ChArUco views

@lru_cache(maxsize=4)
def _normalised_rays(K_bytes: bytes, dist_bytes: bytes, size: tuple[int, int]):
    """Undistorted normalised coordinates (x, y) of every pixel centre, float64 (H, W) each."""
    import cv2
    K = np.frombuffer(K_bytes).reshape(3, 3)
    dist = np.frombuffer(dist_bytes)
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    n = cv2.undistortPoints(pts, K, dist, criteria=crit).reshape(h, w, 2)
    return frozen(np.ascontiguousarray(n[..., 0]), np.ascontiguousarray(n[..., 1]))


def normalised_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Cached per camera; ≈ 1 s for a 2592×2048 image the first time."""
    return _normalised_rays(camera.K.tobytes(), camera.dist.tobytes(), camera.image_size)


@dataclass
class CharucoTruth:
    rvec: np.ndarray          # (3,) board → camera rotation (Rodrigues)
    tvec: np.ndarray          # (3,) mm
    corner_ids: np.ndarray    # (N,) ids of chessboard corners inside the image
    corners_px: np.ndarray    # (N, 2) their projections (distorted image)


def render_charuco_view(board, camera: Camera, rvec, tvec, seed=0, *, px_per_mm: float = 8.0,
                        background: float = 150.0, appearance: Appearance | None = None
                        ) -> tuple[np.ndarray, CharucoTruth]:
    """A flat ChArUco board (``perception.charuco.BoardSpec``) seen in pose (rvec, tvec).

    The board's printed image (``generateImage`` at ``px_per_mm``) is prefiltered with the
    optical PSF scaled to the board, then sampled through the exact lens model: for every
    image pixel the undistorted ray meets the board plane at board (x, y) mm, which maps to
    print pixel (x·px_per_mm − 0.5, y·px_per_mm − 0.5) (print pixel centres are at integer
    coordinates). Sensor noise is added; no motion blur (the board is still).
    """
    import cv2
    rng = np.random.default_rng(seed)
    look = appearance or Appearance()
    cv_board = board.make()
    w_mm, h_mm = board.size_mm
    print_size = (int(round(w_mm * px_per_mm)), int(round(h_mm * px_per_mm)))
    printed = cv_board.generateImage(print_size, marginSize=0, borderBits=1).astype(np.float32)
    # print black/white → NIR grey levels of ink and paper
    printed = 20.0 + printed * (220.0 / 255.0)
    rvec = np.asarray(rvec, float).ravel()
    tvec = np.asarray(tvec, float).ravel()
    R, _ = cv2.Rodrigues(rvec)
    distance = float(np.linalg.norm(tvec))
    sigma_print = look.optical_sigma_px * distance / camera.fx * px_per_mm
    printed = cv2.GaussianBlur(printed, (0, 0), sigma_print)

    xn, yn = normalised_rays(camera)
    Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], tvec]))   # normalised → board mm
    den = Hinv[2, 0] * xn + Hinv[2, 1] * yn + Hinv[2, 2]
    bx = (Hinv[0, 0] * xn + Hinv[0, 1] * yn + Hinv[0, 2]) / den
    by = (Hinv[1, 0] * xn + Hinv[1, 1] * yn + Hinv[1, 2]) / den
    # rays that meet the plane behind the camera see background
    behind = (R[:, 2] @ tvec) * den <= 0
    map_x = (bx * px_per_mm - 0.5).astype(np.float32)
    map_y = (by * px_per_mm - 0.5).astype(np.float32)
    map_x[behind] = -10.0
    img = cv2.remap(printed, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=background)
    img += white_noise(img.shape, look.noise_sigma, rng)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8)

    corners3d = np.asarray(cv_board.getChessboardCorners(), float).reshape(-1, 3)
    uv, _ = cv2.projectPoints(corners3d, rvec, tvec, camera.K, camera.dist)
    uv = uv.reshape(-1, 2)
    w, h = camera.image_size
    ok = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    ids = np.flatnonzero(ok)
    return image, CharucoTruth(rvec, tvec, ids, uv[ok])


def random_board_poses(n: int, board, camera: Camera, seed=0, *,
                       distance_mm: float = 900.0, max_tilt_deg: float = 35.0,
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` poses (rvec, tvec) that keep the whole board inside the image: tilts up to
    ``max_tilt_deg`` about random in-plane axes, any in-plane rotation, distance ± 10 %,
    position spread over the field of view (rejection sampling)."""
    import cv2
    rng = np.random.default_rng(seed)
    w_mm, h_mm = board.size_mm
    corners = np.array([[0, 0, 0], [w_mm, 0, 0], [w_mm, h_mm, 0], [0, h_mm, 0]], float)
    centre = np.array([w_mm / 2, h_mm / 2, 0.0])
    w, h = camera.image_size
    poses = []
    while len(poses) < n:
        tilt = np.deg2rad(rng.uniform(10.0, max_tilt_deg))
        axis_angle = rng.uniform(0, 2 * np.pi)
        spin = rng.uniform(-np.pi, np.pi)
        R_spin, _ = cv2.Rodrigues(np.array([0.0, 0.0, spin]))
        R_tilt, _ = cv2.Rodrigues(tilt * np.array([np.cos(axis_angle), np.sin(axis_angle), 0]))
        R = R_tilt @ R_spin
        z = distance_mm * rng.uniform(0.9, 1.1)
        u, v = rng.uniform(0.3 * w, 0.7 * w), rng.uniform(0.3 * h, 0.7 * h)
        c_cam = np.array([(u - camera.K[0, 2]) / camera.fx, (v - camera.K[1, 2]) / camera.K[1, 1],
                          1.0]) * z
        tvec = c_cam - R @ centre
        rvec, _ = cv2.Rodrigues(R)
        uv, _ = cv2.projectPoints(corners, rvec, tvec, camera.K, camera.dist)
        uv = uv.reshape(-1, 2)
        if (uv[:, 0].min() > 20 and uv[:, 0].max() < w - 21 and uv[:, 1].min() > 20
                and uv[:, 1].max() < h - 21):
            poses.append((rvec.ravel(), tvec))
    return poses
