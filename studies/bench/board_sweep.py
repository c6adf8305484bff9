"""Boards and photos unlike ours through ``sortcal intrinsics`` (round 10, boards12): each case
renders views through a known camera (:func:`perception.boards.render_view`) or transforms the
real chessboard photos of ``tests/data/chessboard`` (published calibration), runs the command as
a user would (a subprocess, the files on disk) and scores it against the truth: fx, fy, cx, cy
error against the σ the file reports (z = error / σ: is σ honest?), the lens error over the part
of the image the file lets downstream use (the fitted camera against the true one, px), exit
status, the message, tracebacks and CPU time.

    python -m studies.bench.board_sweep [-o DIR] [--cases a,b] [--json FILE]

A case says what a right answer is: ``use`` (exit 0 expected, the figures must be within their
σ), ``flag`` (the views cannot give a trustworthy camera: exit 3 or 2) or ``refuse`` (wrong
input: exit 2 with a message). A **fault** is a traceback, an exit 0 whose error exceeds
:data:`Z_FAULT` σ (or :data:`LENS_FAULT_PX` of lens error where the file lets it be used), or
an exit 0 for a case that must be flagged or refused.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinematics.camera import Camera
from perception.boards import Board, render_view

REAL = Path(__file__).resolve().parents[2] / "tests" / "data" / "chessboard"
PUBLISHED_LEFT = {"fx": 535.91573396163199, "fy": 535.91573396163199, "cx": 342.28315473308373,
                  "cy": 235.57082909788173}
Z_FAULT = 3.0                 # an exit 0 whose |error| / σ exceeds this for fx, fy, cx or cy
LENS_FAULT_PX = 2.0           # … or whose lens is this far off the truth where it may be used
NAMES = ("fx", "fy", "cx", "cy")


@dataclass
class Case:
    """Files to give the command, its board options, the truth and what a right answer is."""

    files: list
    args: list
    truth: dict | None            # fx fy cx cy of the true (or published) camera
    expect: str                   # "use" | "flag" | "refuse"
    lens: object = None           # the true camera (Camera) or a fisheye (callable pixel → ray)
    note: str = ""
    extra: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------- true cameras

def pinhole(size, f, dist=(0, 0, 0, 0, 0), c_off=(3.7, -2.9)) -> Camera:
    w, h = size
    return Camera([[f, 0, (w - 1) / 2 + c_off[0]], [0, f * 1.002, (h - 1) / 2 + c_off[1]], [0, 0, 1]],
                  list(dist), size)


MILD = pinhole((800, 600), 900.0, (-0.15, 0.05, 3e-4, -2e-4, 0.0))
WIDE = pinhole((1280, 1024), 781.0, (0.05, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0))  # rational barrel


@dataclass(frozen=True)
class Fisheye:
    """An equidistant fisheye (r = f·θ), beyond OpenCV's rational model: its inverse as a
    render lens (pixel → normalised ray) and its forward projection for scoring."""

    f: float
    cx: float
    cy: float
    size: tuple

    def camera(self) -> Camera:             # the companion pinhole: K and the image size
        return Camera([[self.f, 0, self.cx], [0, self.f, self.cy], [0, 0, 1]], [0.0] * 5, self.size)

    def __call__(self, u, v):
        du, dv = (np.asarray(u) - self.cx) / self.f, (np.asarray(v) - self.cy) / self.f
        theta = np.hypot(du, dv)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(theta > 1e-12, np.tan(np.minimum(theta, 1.55)) / theta, 1.0)
        return du * s, dv * s

    def project(self, xn, yn):
        r = np.hypot(xn, yn)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 1e-12, np.arctan(r) / r, 1.0)
        return self.cx + self.f * xn * s, self.cy + self.f * yn * s


FISHEYE = Fisheye(470.0, 643.1, 509.4, (1280, 1024))     # 80° half-angle at the image corner


# ---------------------------------------------------------------------------- rendering

# corner views: (the board's centre at this fraction of the image from a corner, this many
# times farther than the other views); views 5–8 reach closer with a smaller board
CORNER_VIEWS = ((0.12, 1.8),) * 4 + ((0.05, 2.5),) * 4


def _poses(board: Board, camera: Camera, n: int, rng, fill: float, tilt: float, corner_views: int,
           lens=None, spots=None, whole=True):
    """Board poses: centres on a 3 × 3 grid of the image (``spots``: other image fractions),
    then ``corner_views`` near the corners; the board's width ``fill`` of the image width, all
    its points inside the image (``whole``) — moved back until they are."""
    import cv2
    w, h = camera.image_size
    pts = board.points_mm()
    centre = pts.mean(axis=0)
    bw = np.ptp(pts[:, 0]) + 2 * board.square_mm
    grid = spots or [(u, v) for v in (0.25, 0.5, 0.75) for u in (0.25, 0.5, 0.75)]
    corners = [(a if k % 4 in (0, 3) else 1 - a, a if k % 4 in (0, 2) else 1 - a, depth)
               for k, (a, depth) in enumerate(CORNER_VIEWS)]
    out = []
    for i in range(n + corner_views):
        fu, fv, depth = (*grid[i % len(grid)], 1.0) if i < n else corners[(i - n) % len(corners)]
        rvec = np.array([rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-0.3, 0.3)])
        if tilt < 0.05:
            rvec[2] = rng.uniform(-0.05, 0.05)
        R = cv2.Rodrigues(rvec)[0]
        z = camera.fx * bw / (fill * w) * depth
        for _ in range(12):
            xn, yn = _ray(camera, lens, fu * (w - 1), fv * (h - 1))
            tvec = -R @ centre + np.array([xn * z, yn * z, z])
            uv = _project(camera, lens, pts, rvec, tvec)
            if not whole or np.all((uv > 3) & (uv < (w - 4, h - 4))):
                break
            z *= 1.12
            fu, fv = 0.5 + 0.85 * (fu - 0.5), 0.5 + 0.85 * (fv - 0.5)
        out.append((rvec, tvec))
    return out


def _ray(camera, lens, u, v):
    if lens is not None:
        x, y = lens(np.array([u]), np.array([v]))
        return float(x[0]), float(y[0])
    from kinematics.camera import pixels_to_normalized
    x, y = pixels_to_normalized(np.array([u]), np.array([v]), camera.K, camera.dist)
    return float(x[0]), float(y[0])


def _project(camera, lens, pts, rvec, tvec):
    import cv2
    if lens is None:
        return cv2.projectPoints(pts, rvec, tvec, camera.K, camera.dist)[0].reshape(-1, 2)
    p = pts @ cv2.Rodrigues(rvec)[0].T + tvec
    u, v = lens.project(p[:, 0] / p[:, 2], p[:, 1] / p[:, 2])
    return np.column_stack([u, v])


def render_set(d: Path, board: Board, camera: Camera, n: int = 10, seed: int = 0, *, fill=0.45,
               tilt=0.5, corner_views=4, lens=None, spots=None, whole=True, ext=".png",
               change=None, supersample=None) -> list:
    """Render ``n`` + ``corner_views`` views into ``d``; ``change(img, rng, i, pose)`` may alter
    each image (blur, glare, …). Returns the file names."""
    import cv2

    from studies.bench.intrinsics_corners import degrade
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    w, h = camera.image_size
    ss = supersample or (2 if w * h <= 1.4e6 else 1)
    # the print at least twice the image's sampling of the board
    px_mm = max(4.0, 2.5 * fill * w / (np.ptp(board.points_mm()[:, 0]) + 2 * board.square_mm))
    files = []
    for i, pose in enumerate(_poses(board, camera, n, rng, fill, tilt, corner_views, lens, spots,
                                    whole)):
        img = render_view(board, camera, *pose, px_per_mm=px_mm, supersample=ss, lens=lens)
        img = degrade(img, rng, blur=0.6 if ss == 1 else 0.0)
        if change is not None:
            img = change(img, rng, i, pose)
        f = d / f"view{i:02d}{ext}"
        cv2.imwrite(str(f), img, [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == ".jpg" else [])
        files.append(f)
    return files


def truth_of(camera: Camera) -> dict:
    K = camera.K
    return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}


def board_args(board: Board) -> list:
    a = ["--board", board.kind, "--squares", *map(str, board.squares), "--square-mm", f"{board.square_mm:g}"]
    if board.kind == "charuco":
        a += ["--marker-mm", f"{board.marker_mm:g}", "--dictionary", board.dictionary]
    return a


def rendered(d, board, camera, expect="use", args=None, **kw) -> Case:
    files = render_set(d, board, camera, **kw)
    lens = kw.get("lens")
    return Case(files, args or board_args(board), truth_of(camera), expect, lens or camera)


# ---------------------------------------------------------------------------- real photos

def real_set(d: Path, change=None, names=None, scale=1.0, flip=None) -> tuple[list, dict]:
    """The real chessboard photos (``names``: a subset) changed by ``change(img, rng)``, scaled
    by ``scale`` or flipped (``flip``: OpenCV's code); the published calibration moved alike."""
    import cv2
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(7)
    files = []
    for f in sorted(REAL.glob("left*.jpg")):
        if names and f.stem not in names:
            continue
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if scale != 1.0:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA
                             if scale < 1 else cv2.INTER_CUBIC)
        if flip is not None:
            img = cv2.flip(img, flip)
        if change is not None:
            img = change(img, rng)
        out = d / f"{f.stem}.png"
        cv2.imwrite(str(out), img)
        files.append(out)
    t = dict(PUBLISHED_LEFT)
    if scale != 1.0:
        t = {"fx": t["fx"] * scale, "fy": t["fy"] * scale, "cx": scale * (t["cx"] + 0.5) - 0.5,
             "cy": scale * (t["cy"] + 0.5) - 0.5}
    if flip in (1, -1):
        t["cx"] = 640 * scale - 1 - t["cx"]
    if flip in (0, -1):
        t["cy"] = 480 * scale - 1 - t["cy"]
    return files, t


REAL_ARGS = ["--board", "chessboard", "--squares", "10", "7", "--square-mm", "25"]


def real(d, expect="use", args=None, **kw) -> Case:
    files, t = real_set(d, **kw)
    return Case(files, args or REAL_ARGS, t, expect, None, "published calibration as truth")


# ---------------------------------------------------------------------------- image changes

def glare(img, rng, *_):
    """A saturated specular patch over part of the board (an elliptical highlight)."""
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = rng.uniform(0.35, 0.65) * w, rng.uniform(0.35, 0.65) * h
    g = np.exp(-(((xx - cx) / (0.12 * w)) ** 2 + ((yy - cy) / (0.08 * h)) ** 2))
    return np.clip(img + 400.0 * g, 0, 255).astype(np.uint8)


def low_contrast(img, rng, *_):
    """Ink and paper 20 grey levels apart (a dim, flat light), noise σ 1.5."""
    f = 110 + (img.astype(np.float32) - 128) * (20.0 / 200.0)
    return np.clip(f + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)


def blur(sigma):
    def change(img, rng, *_):
        import cv2
        return cv2.GaussianBlur(img, (0, 0), sigma)
    return change


def jpeg(q):
    def change(img, rng, *_):
        import cv2
        return cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])[1], 0)
    return change


def inverted(img, rng, *_):
    return (255 - img).astype(np.uint8)


def occluded(img, rng, i, pose):
    """A grey hand-sized rectangle over a quarter of the image's middle (every other view)."""
    if i % 2:
        return img
    h, w = img.shape
    out = img.copy()
    x0, y0 = int(rng.uniform(0.3, 0.5) * w), int(rng.uniform(0.3, 0.5) * h)
    out[y0:y0 + h // 5, x0:x0 + w // 6] = 90
    return out


# ---------------------------------------------------------------------------- the cases

CHESS = Board("chessboard", (10, 7), 20.0)
CHARUCO = Board("charuco", (8, 6), 30.0, 22.0, "DICT_5X5_100")
CIRCLES = Board("circles", (9, 7), 20.0)
ACIRCLES = Board("acircles", (5, 9), 15.0)


def R(**kw):
    """A rendered case (:func:`rendered` with these arguments)."""
    return lambda d: rendered(d, **kw)


def _big(size, f, k1) -> Camera:
    return pinhole(size, f, (k1, k1 * -0.2, 0, 0, 0))


def cases() -> dict:
    """name → function(dir) → Case."""
    return {**lens_and_board_cases(), **option_cases(), **image_cases(), **real_cases()}


def lens_and_board_cases() -> dict:
    big = _big
    return {
        "reference: chessboard 10×7, 800×600, 14 views": R(board=CHESS, camera=MILD),
        "1280×1024": R(board=CHESS, camera=big((1280, 1024), 1450.0, -0.12)),
        "2592×2048": R(board=CHESS, camera=big((2592, 2048), 2900.0, -0.10)),
        "4096×3000": R(board=CHARUCO, camera=big((4096, 3000), 4300.0, -0.08), n=8),
        "wide-angle rational barrel (corner ×0.6)": R(board=CHARUCO, camera=WIDE, fill=0.4,
                                                      corner_views=8),
        "fisheye equidistant (80° at the corner)": lambda d: rendered(
            d, CHARUCO, FISHEYE.camera(), "flag", lens=FISHEYE, fill=0.4, tilt=0.4),
        "chessboard 4×4": R(board=Board("chessboard", (4, 4), 40.0), camera=MILD, fill=0.3,
                            corner_views=8),
        "chessboard 5×4 (odd×even)": R(board=Board("chessboard", (5, 4), 40.0), camera=MILD, fill=0.3,
                                       corner_views=8),
        "chessboard 15×11": R(board=Board("chessboard", (15, 11), 12.0), camera=MILD, fill=0.55),
        "chessboard 9×9 (odd, symmetric)": R(board=Board("chessboard", (9, 9), 20.0), camera=MILD),
        "charuco 4×4": R(board=Board("charuco", (4, 4), 40.0, 30.0, "DICT_4X4_50"), camera=MILD,
                         fill=0.35, corner_views=8),
        "charuco 15×11, 5X5_100": R(board=Board("charuco", (15, 11), 12.0, 9.0, "DICT_5X5_100"),
                                    camera=MILD, fill=0.6),
        "charuco 8×6, 4X4_50": R(board=Board("charuco", (8, 6), 30.0, 22.0, "DICT_4X4_50"), camera=MILD),
        "charuco 8×6, APRILTAG_36h11": R(board=Board("charuco", (8, 6), 30.0, 22.0,
                                                     "DICT_APRILTAG_36h11"), camera=MILD),
    }


def option_cases() -> dict:
    """Board options a user gets wrong."""
    return {
        "charuco 15×11 with 4X4_50 (too few markers)": R(
            board=CHARUCO, camera=MILD, n=3, corner_views=0, expect="refuse",
            args=board_args(Board("charuco", (15, 11), 12.0, 9.0, "DICT_4X4_50"))),
        "charuco: wrong --squares (9 7 for 8 6)": R(board=CHARUCO, camera=MILD, expect="refuse",
                                                    args=board_args(Board("charuco", (9, 7), 30.0, 22.0,
                                                                          "DICT_5X5_100"))),
        "charuco: --squares swapped (6 8)": R(board=CHARUCO, camera=MILD, expect="refuse",
                                              args=board_args(Board("charuco", (6, 8), 30.0, 22.0,
                                                                    "DICT_5X5_100"))),
        # the corners are found on the image (markers only name them): harmless if right
        "charuco: wrong --marker-mm (15 for 22)": R(board=CHARUCO, camera=MILD,
                                                    args=board_args(Board("charuco", (8, 6), 30.0, 15.0,
                                                                          "DICT_5X5_100"))),
        "charuco: wrong --square-mm (25 for 30)": R(board=CHARUCO, camera=MILD,
                                                    args=board_args(Board("charuco", (8, 6), 25.0, 22.0,
                                                                          "DICT_5X5_100"))),
        # OpenCV finds a genuine 8 × 6 part of the 9 × 6 inner corners in some photos: a true board
        "chessboard: wrong --squares (9 7 for 10 7)": lambda d: real(d, "use", REAL_ARGS[:2] + [
            "--squares", "9", "7", "--square-mm", "25"]),
        "chessboard: wrong --square-mm (30 for 25)": lambda d: real(d, args=REAL_ARGS[:-1] + ["30"]),
    }


def image_cases() -> dict:
    """Rendered views as a user shoots them: out of view, occluded, blurred, too few, …"""
    return {
        "charuco partly out of view": R(board=CHARUCO, camera=MILD, fill=0.8, whole=False),
        "charuco occluded (every other view)": R(board=CHARUCO, camera=MILD, change=occluded),
        "chessboard partly out of view": R(board=CHESS, camera=MILD, fill=0.8, whole=False,
                                           expect="flag"),
        "rendered defocus σ 2.5 px": R(board=CHESS, camera=MILD, change=blur(2.5)),
        "rendered glare": R(board=CHARUCO, camera=MILD, change=glare),
        "rendered low contrast (20 grey)": R(board=CHARUCO, camera=MILD, change=low_contrast),
        "rendered JPEG q 30": R(board=CHESS, camera=MILD, change=jpeg(30)),
        "50 views": R(board=CHESS, camera=MILD, n=46),
        "3 views": R(board=CHESS, camera=MILD, n=3, corner_views=0, expect="flag"),
        "fronto-parallel (tilt < 1°)": R(board=CHESS, camera=MILD, tilt=0.01, expect="flag"),
        "nearly fronto-parallel (tilt ≤ 4°)": R(board=CHESS, camera=MILD, tilt=0.07, expect="flag"),
        "centre only (board 25 % wide)": R(board=CHESS, camera=MILD, fill=0.25, corner_views=0,
                                           spots=[(0.5, 0.5), (0.45, 0.5), (0.55, 0.5), (0.5, 0.45)],
                                           expect="flag"),
        "white-on-black chessboard": R(board=CHESS, camera=MILD, change=inverted),
        "white-on-black charuco": R(board=CHARUCO, camera=MILD, change=inverted),
        "white-on-black circles": R(board=CIRCLES, camera=MILD, change=inverted),
        "circles 9×7 steep (no --dot-mm)": R(board=CIRCLES, camera=MILD, tilt=0.8),
        "circles 9×7 steep (--dot-mm)": lambda d: rendered(
            d, CIRCLES, MILD, args=board_args(CIRCLES) + ["--dot-mm", f"{2 * CIRCLES.circle_radius_mm():g}"],
            tilt=0.8),
        "acircles 5×9 steep (no --dot-mm)": R(board=ACIRCLES, camera=MILD, tilt=0.8),
    }


def real_cases() -> dict:
    """The real chessboard photos, changed."""
    return {
        "real: chessboard photos (published)": lambda d: real(d),
        "real: mirrored left-right": lambda d: real(d, flip=1),
        "real: turned half round": lambda d: real(d, flip=-1),
        "real: white-on-black": lambda d: real(d, change=lambda im, r: 255 - im),
        "real: ×2 (1280×960)": lambda d: real(d, scale=2.0),
        "real: ×4 (2560×1920)": lambda d: real(d, scale=4.0),
        "real: JPEG q 20": lambda d: real(d, change=lambda im, r: jpeg(20)(im, r)),
        "real: blur σ 3": lambda d: real(d, change=lambda im, r: blur(3.0)(im, r)),
        "real: low contrast": lambda d: real(d, change=lambda im, r: low_contrast(im, r)),
        "real: glare": lambda d: real(d, change=lambda im, r: glare(im, r)),
        "real: 3 views": lambda d: real(d, "flag", names=["left01", "left02", "left03"]),
        "real: mixed sizes (one ×0.5)": lambda d: _mixed(d),
    }


def _mixed(d: Path) -> Case:
    import cv2
    c = real(d)
    img = cv2.imread(str(c.files[3]), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(c.files[3]), cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
    c.expect = "refuse"
    return c


# ---------------------------------------------------------------------------- run and score

def run_cli(files, args, out: Path) -> dict:
    cmd = [sys.executable, "-m", "calib.cli", "intrinsics", *map(str, files), *args, "-o", str(out),
           "--json"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.time()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    block = None
    if p.returncode in (0, 3) and p.stdout.strip():
        try:
            block = json.loads(p.stdout.strip().splitlines()[-1])
        except json.JSONDecodeError:
            block = None
    said = [ln for ln in p.stderr.splitlines() if ln.startswith("sortcal")]
    return {"exit": p.returncode, "traceback": "Traceback" in p.stderr, "block": block,
            "said": said[-1] if said else p.stderr.strip()[-200:], "cpu_s": cpu,
            "wall_s": time.time() - t0, "stderr": p.stderr}


def lens_error_px(block: dict, lens, n: int = 60) -> float | None:
    """Largest distance (px) between where the true lens and the written camera put the same ray,
    over a grid of the pixels the file lets downstream use (its valid region), after the small
    rotation of the camera frame that fits best (a principal point off by δ with the poses turned
    to match is the same camera downstream, where the camera's pose is calibrated with it)."""
    from kinematics.camera import pixels_to_normalized
    cam = Camera.from_dict(block)
    w, h = cam.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    u, v = u.ravel(), v.ravel()
    inside = cam.in_valid_region(np.column_stack([u, v]))
    u, v = u[inside], v[inside]
    if not len(u):
        return None
    if isinstance(lens, Camera):
        x, y = pixels_to_normalized(u, v, lens.K, lens.dist)
    else:
        x, y = lens(u, v)
    ok = np.isfinite(x) & np.isfinite(y)
    rays, pix = np.column_stack([x, y, np.ones_like(x)])[ok], np.column_stack([u, v])[ok]

    def residual(rvec):
        import cv2
        p = cam.project(rays @ cv2.Rodrigues(rvec)[0].T)
        return np.nan_to_num((p - pix).ravel(), nan=1e3)

    from scipy.optimize import least_squares
    e = residual(least_squares(residual, np.zeros(3)).x).reshape(-1, 2)
    return float(np.max(np.hypot(e[:, 0], e[:, 1])))


def score(case: Case, r: dict) -> dict:
    b = r["block"]
    row = {"expect": case.expect, "exit": r["exit"], "traceback": r["traceback"],
           "cpu_s": round(r["cpu_s"], 1), "said": r["said"]}
    if b is not None:
        K, std = b["K"], b["std"]
        got = {"fx": K[0][0], "fy": K[1][1], "cx": K[0][2], "cy": K[1][2]}
        row.update(model=b["model"], views=b["views"], warnings=b["warnings"],
                   sigma_fx_rel=std["fx"] / got["fx"])
        if case.truth:
            err = {k: got[k] - case.truth[k] for k in NAMES}
            row["err"] = {k: round(v, 3) for k, v in err.items()}
            row["fx_rel_err"] = err["fx"] / case.truth["fx"]
            row["z"] = {k: round(err[k] / std[k], 2) if std[k] > 0 else None for k in NAMES}
        if case.lens is not None:
            try:
                row["lens_px"] = lens_error_px(b, case.lens)
            except Exception as exc:    # noqa: BLE001 (a lens the reader refuses: said, not scored)
                row["lens_px"] = f"not read: {exc}"
    row["verdict"] = verdict(row)
    return row


def verdict(row: dict) -> str:
    if row["traceback"]:
        return "FAULT: traceback"
    if row["exit"] not in (0, 2, 3):
        return f"FAULT: exit {row['exit']}"
    if row["exit"] == 0:
        if row["expect"] != "use":
            return f"FAULT: exit 0, should be {row['expect']}d"
        z = [abs(v) for v in (row.get("z") or {}).values() if v is not None]
        if z and max(z) > Z_FAULT:
            return f"FAULT: exit 0, error {max(z):.1f} σ"
        lens = row.get("lens_px")
        if isinstance(lens, float) and lens > LENS_FAULT_PX:
            return f"FAULT: exit 0, lens {lens:.1f} px off in its valid region"
        return "ok"
    if row["expect"] == "use":
        return "flagged" if row["exit"] == 3 else "refused"
    return "ok"


def fmt(name: str, row: dict) -> str:
    z = row.get("z") or {}
    zs = "/".join(f"{z[k]:+.1f}" if z.get(k) is not None else "–" for k in NAMES) if z else "–"
    rel = f"{100 * row['fx_rel_err']:+.2f}%" if "fx_rel_err" in row else "–"
    sig = f"{100 * row['sigma_fx_rel']:.2f}%" if "sigma_fx_rel" in row else "–"
    lens = row.get("lens_px")
    lens = f"{lens:.2f}" if isinstance(lens, float) else "–"
    return (f"| {name} | {row['expect']} | {row['exit']} | {row.get('model', '–')} | {rel} | {sig} | "
            f"{zs} | {lens} | {row['cpu_s']:.1f} | {row['verdict']} |")


HEADER = ("| case | expect | exit | model | fx err | σ(fx)/fx | z fx/fy/cx/cy | lens px | CPU s | verdict |\n"
          "|---|---|---|---|---|---|---|---|---|---|")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", type=Path, help="folder for the images (default: a temporary one)")
    ap.add_argument("--cases", help="comma-separated substrings of case names")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    root = args.out or Path(tempfile.mkdtemp(prefix="board_sweep_"))
    root.mkdir(parents=True, exist_ok=True)
    wanted = [s.strip() for s in args.cases.split(",")] if args.cases else None
    results = {}
    print(HEADER, flush=True)
    for i, (name, make) in enumerate(cases().items()):
        if wanted and not any(s in name for s in wanted):
            continue
        d = root / f"c{i:02d}"
        case = make(d)
        r = run_cli(case.files, case.args, d / "camera.json")
        row = score(case, r)
        results[name] = row
        print(fmt(name, row), flush=True)
        if row["verdict"] != "ok" or row["exit"]:
            print(f"    said: {row['said'][:300]}", flush=True)
            for w in row.get("warnings", []):
                print(f"    warning: {w[:200]}", flush=True)
        if args.json:
            args.json.write_text(json.dumps(results, indent=1, default=str))
    faults = [n for n, r in results.items() if r["verdict"].startswith("FAULT")]
    print(f"\n{len(results)} cases, {len(faults)} faults" + (": " + "; ".join(faults) if faults else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
