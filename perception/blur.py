"""Motion blur measured in a belt frame itself, from the edges of the lumps found in it.

The belt travels along the image's u axis (the renderer's smear, the detector's assumption,
docs/spec.md §1: camera x = belt X). A smear of L px during the exposure widens an edge only
along the travel: across an edge whose normal makes the angle θ with u, the profile is the
sharp step convolved with a box of L·|cos θ| and with the blur of the optics (or a defocus),
which is the same in every direction. So edges whose normal lies along u are widened by the
smear and edges whose normal lies along v are not: the latter give the blur every edge has
(a Gaussian σ), the former the box on top of it.

Profiles are sampled across the outlines the detector cut at half height (a few thousand
samples, not the whole frame: :data:`MAX_PROFILES` per direction), each scaled from one
end's grey (0) to the other's (1) by the medians of the ends and shifted to cross ½ at its
middle; the median profile of each direction (robust to lump texture, veins, glints, noise,
a touching neighbour) is fitted by least squares with the model step ⊗ box ⊗ Gaussian
(:func:`step_response`, tabulated per σ and per box step as needed and cached). A smear too
long for the profiles is looked at again with profiles ``LONGER`` times longer; one beyond
that (≈ 150 px) reads as about that much. A belt running along v is not measured: its smear
would read as a larger σ (defocus).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from kinematics.frozen import frozen

HALF_PX = 48             # profile half-length across the edge, px
ENDS_PX = 10             # samples at each end whose median is that side's grey
TANGENT_PX = 10          # outline points either side that give its direction
STEP_PX = 4              # outline points between two candidate profiles
ALONG_U = np.cos(np.deg2rad(20.0))   # |cos θ| at least this: the normal lies along u ...
ALONG_V = np.sin(np.deg2rad(6.0))    # ... at most this: along v
MIN_CONTRAST = 10.0      # grey levels between the ends of a profile that is used
MAX_OFFSET_PX = 8.0      # its ½ crossing at most this far from the outline point
MIN_PROFILES = 12        # per direction, else no estimate
MAX_PROFILES = 96        # per direction (evenly thinned beyond)
BOX_STEP_PX, SIGMA_STEP_PX = 0.25, 0.1
MAX_BOX_PX = 2.0 * (HALF_PX - ENDS_PX)         # the longest smear the profiles can hold
SIGMA_RANGE_PX = (0.3, 8.0)
LONGER = 2               # a second look with profiles (ends, offsets) this many times longer
LONG_SMEAR = 0.6         # ... when the first reads a smear past this share of MAX_BOX_PX, or
                         # keeps too few edges across u while those across v are there


@dataclass
class BlurEstimate:
    """``motion_px``: the smear along u (px, the belt's travel during the exposure), None
    when fewer than :data:`MIN_PROFILES` edges each way could be measured; ``sigma_px``: the
    blur every edge has (optics and defocus, a Gaussian σ px); ``profiles``: the edges used
    across u and across v."""

    motion_px: float | None
    sigma_px: float | None
    profiles: tuple[int, int]


def estimate_motion_blur(image: np.ndarray, outlines) -> BlurEstimate:
    """The motion blur of a grey frame (H, W) uint8 from the outlines of lumps in it (each
    (M, 2) int, a closed chain of pixels, as :attr:`perception.lumps.Lump.contour`; leave out
    lumps the image edge cuts). A smear too long for the profiles (edges across u lost, or
    read past ``LONG_SMEAR`` of what they hold) is looked at again with ``LONGER`` ones."""
    normals, points = _outline_normals(outlines)
    first = _estimate(image, normals, points, 1)
    u, v = first.profiles
    lost = u < MIN_PROFILES <= v
    if lost or first.motion_px is not None and first.motion_px > LONG_SMEAR * MAX_BOX_PX:
        second = _estimate(image, normals, points, LONGER)
        if second.motion_px is not None or lost:
            return second
    return first


def _estimate(image: np.ndarray, normals: np.ndarray, points: np.ndarray, longer: int
              ) -> BlurEstimate:
    """:func:`estimate_motion_blur` with profiles, their ends and offsets ``longer`` times
    the usual."""
    cos = np.abs(normals[:, 0])
    chosen = [_thinned(np.flatnonzero(cos >= ALONG_U)), _thinned(np.flatnonzero(cos <= ALONG_V))]
    both = np.concatenate(chosen)
    profiles, kept = _scaled_profiles(image, points[both], normals[both], longer)
    split = int(np.searchsorted(kept, len(chosen[0])))       # kept is sorted: u's first
    counts = (split, len(kept) - split)
    if min(counts) < MIN_PROFILES:
        return BlurEstimate(None, None, counts)
    facing = cos[both[kept]]
    median_u, median_v = (_middle(np.ascontiguousarray(p.T), 1)
                          for p in (profiles[:split], profiles[split:]))
    motion, sigma = _fit(median_u, float(facing[:split].mean()), median_v,
                         float(facing[split:].mean()), longer)
    return BlurEstimate(motion, sigma, counts)


def _thinned(index: np.ndarray) -> np.ndarray:
    """At most ``MAX_PROFILES`` of ``index``, evenly spread."""
    if len(index) <= MAX_PROFILES:
        return index
    return index[np.linspace(0, len(index) - 1, MAX_PROFILES).astype(int)]


def _outline_normals(outlines) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (N, 2) and points (N, 2) float32 every ``STEP_PX`` along each outline
    (outlines shorter than 4 × ``TANGENT_PX`` left out)."""
    chains = [np.asarray(c, np.float32).reshape(-1, 2) for c in outlines]
    chains = [c for c in chains if len(c) >= 4 * TANGENT_PX]
    if not chains:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    every = np.concatenate(chains)
    sizes = np.array([len(c) for c in chains])
    picks = (sizes + STEP_PX - 1) // STEP_PX
    first = np.repeat(np.cumsum(sizes) - sizes, picks)        # each pick's chain start
    size = np.repeat(sizes, picks)
    along = (np.arange(picks.sum()) - np.repeat(np.cumsum(picks) - picks, picks)) * STEP_PX
    t = (every[first + (along + TANGENT_PX) % size]
         - every[first + (along - TANGENT_PX) % size])
    norm = np.hypot(t[:, 0], t[:, 1])
    ok = norm > 0
    return np.column_stack([t[ok, 1], -t[ok, 0]]) / norm[ok, None], every[first + along][ok]


def _scaled_profiles(image: np.ndarray, points: np.ndarray, normals: np.ndarray,
                     longer: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Profiles (K, 2·HALF_PX·longer + 1) across the edge at ``points`` along ``normals``,
    scaled 0 … 1 between their ends' medians and shifted to cross ½ at the middle, and the
    indices (K,) of the points they are of: those that leave the image, have too little
    contrast or cross ½ too far off are left out."""
    import cv2
    half, ends_px = HALF_PX * longer, ENDS_PX * longer
    s = np.arange(-half, half + 1, dtype=np.float32)
    h, w = image.shape
    reach = np.abs(normals) * half + 1
    inside = ((points >= reach) & (points <= np.array([w - 1, h - 1]) - reach)).all(axis=1)
    kept = np.flatnonzero(inside)
    points, normals = points[kept], normals[kept]
    if not len(points):
        return np.zeros((0, s.size), np.float32), kept
    map_u = points[:, :1] + normals[:, :1] * s
    map_v = points[:, 1:] + normals[:, 1:] * s
    profile = cv2.remap(image, map_u, map_v, cv2.INTER_LINEAR).astype(np.float32)
    ends = profile[:, np.r_[:ends_px, s.size - ends_px:s.size]].reshape(-1, 2, ends_px)
    lo, hi = _middle(ends, axis=2).T
    ok = np.flatnonzero(np.abs(hi - lo) >= MIN_CONTRAST)
    centred, rows = _centred((profile[ok] - lo[ok, None]) / (hi - lo)[ok, None],
                             MAX_OFFSET_PX * longer)
    return centred, kept[ok[rows]]


def _middle(a: np.ndarray, axis: int) -> np.ndarray:
    """The median along ``axis`` (of an even count, the lower of the two middle values)."""
    k = (a.shape[axis] - 1) // 2
    return np.take(np.partition(a, k, axis=axis), k, axis=axis)


def _centred(scaled: np.ndarray, max_offset_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Each profile (float32 rows) shifted (linear interpolation) so that its ½ crossing
    nearest the middle lies at the middle, and the rows kept: not those with none within
    ``max_offset_px``."""
    import cv2
    n = scaled.shape[1]
    reach = int(max_offset_px) + 1
    window = scaled[:, n // 2 - reach:n // 2 + reach + 1] >= 0.5
    gap = np.abs(np.arange(2 * reach) + 0.5 - reach)        # crossing between i and i + 1
    dist = np.where(window[:, 1:] != window[:, :-1], gap, np.inf)
    i = np.argmin(dist, axis=1)
    rows = np.flatnonzero(dist[np.arange(len(scaled)), i] <= max_offset_px)
    if not len(rows):
        return scaled[:0], rows
    i = i[rows] + n // 2 - reach
    a, b = scaled[rows, i], scaled[rows, i + 1]
    shift = i + (0.5 - a) / (b - a) - n // 2
    map_u = (np.arange(n, dtype=np.float32) + shift[:, None].astype(np.float32))
    map_v = np.repeat(np.arange(len(rows), dtype=np.float32)[:, None], n, axis=1)
    out = cv2.remap(np.ascontiguousarray(scaled[rows]), map_u, map_v, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out, rows


def step_response(s, box_px, sigma_px):
    """A unit step at 0 convolved with a centred box of ``box_px`` and a Gaussian of
    ``sigma_px``, at ``s`` (arrays broadcast)."""
    sigma = np.maximum(sigma_px, 1e-3)
    box = np.maximum(box_px, 1e-2)
    ramp = sigma / box * (_ndtr_integral((s + box / 2) / sigma)
                          - _ndtr_integral((s - box / 2) / sigma))
    return np.where(np.asarray(box_px) < 1e-2, _ndtr(s / sigma), ramp)


def _ndtr(x):
    """The standard normal distribution function (Abramowitz & Stegun 7.1.26 for erf,
    |error| < 1.5e-7: no SciPy import for a frame's first estimate)."""
    z = np.abs(x) / np.sqrt(2.0)
    k = 1.0 / (1.0 + 0.3275911 * z)
    poly = k * (0.254829592 + k * (-0.284496736 + k * (1.421413741 + k * (-1.453152027
                                                                       + k * 1.061405429))))
    erf = 1.0 - poly * np.exp(-z * z)
    return 0.5 * (1.0 + np.sign(x) * erf)


def _ndtr_integral(x):
    """∫ Φ from −∞ to x."""
    return x * _ndtr(x) + np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi)


SIGMAS_PX = np.arange(SIGMA_RANGE_PX[0], SIGMA_RANGE_PX[1] + SIGMA_STEP_PX / 2, SIGMA_STEP_PX)


@functools.lru_cache(maxsize=None)
def _boxes_px(longer: int) -> np.ndarray:
    """The box lengths fitted to profiles ``longer`` times the usual."""
    return frozen(np.arange(0.0, MAX_BOX_PX * longer + BOX_STEP_PX / 2, BOX_STEP_PX))


@functools.lru_cache(maxsize=None)
def _models_by_sigma(longer: int, box: int) -> np.ndarray:
    """:func:`step_response` (σ, s) float32 for box ``_boxes_px(longer)[box]`` and every
    ``SIGMAS_PX``."""
    s = np.arange(-HALF_PX * longer, HALF_PX * longer + 1, dtype=float)
    return frozen(step_response(s[None, :], _boxes_px(longer)[box], SIGMAS_PX[:, None]
                                ).astype(np.float32))


@functools.lru_cache(maxsize=None)
def _models_by_box(longer: int, sigma: int) -> np.ndarray:
    """:func:`step_response` (box, s) float32 for ``SIGMAS_PX[sigma]`` and every box of
    ``_boxes_px(longer)``."""
    s = np.arange(-HALF_PX * longer, HALF_PX * longer + 1, dtype=float)
    return frozen(step_response(s[None, :], _boxes_px(longer)[:, None], SIGMAS_PX[sigma]
                                ).astype(np.float32))


def _fit(across_u: np.ndarray, cos_u: float, across_v: np.ndarray, cos_v: float,
         longer: int = 1) -> tuple[float, float]:
    """(L, σ) px of the model step ⊗ box(L·|cos θ|) ⊗ Gaussian(σ) fitted by least squares to
    the median profiles across u and across v: σ from those across v, L from those across u,
    twice (σ's edges are not quite across v). The models are cached: a camera's frames
    need the same few."""
    boxes = _boxes_px(longer)
    motion = 0.0
    for _ in range(2):
        k = min(int(round(motion * cos_v / BOX_STEP_PX)), len(boxes) - 1)
        sigma = _least(_models_by_sigma(longer, k), across_v, SIGMAS_PX)
        j = min(max(int(round((sigma - SIGMAS_PX[0]) / SIGMA_STEP_PX)), 0), len(SIGMAS_PX) - 1)
        motion = _least(_models_by_box(longer, j), across_u, boxes) / cos_u
    return float(motion), float(sigma)


def _least(models: np.ndarray, seen: np.ndarray, grid: np.ndarray) -> float:
    """The grid value whose model row is nearest ``seen`` (least squares), refined between
    grid points by a parabola through the three errors around the least."""
    e = ((models - seen.astype(np.float32)) ** 2).sum(axis=1)
    k = int(np.argmin(e))
    if 0 < k < len(e) - 1:
        curve = e[k - 1] - 2 * e[k] + e[k + 1]
        if curve > 0:
            return float(grid[k] + 0.5 * (e[k - 1] - e[k + 1]) / curve * (grid[1] - grid[0]))
    return float(grid[k])
