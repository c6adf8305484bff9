"""Frames unlike ours through ``sortcal detect`` (round 10, photos12): each case renders belt
frames (``perception.render``) the way another plant's camera, belt or light differs — another
sensor size, a strongly distorted lens, lumps much smaller or bigger than ours, a crowded or
empty belt, a belt lighter or darker than its lumps, a saturated belt, strong sensor noise,
heavy motion blur, strong vignetting, seams and streaks on the belt, flickering lamps, the
light changed since the belt was learned, colour and 16-bit files, the belt's edge and the
conveyor's frame in view — and runs the command as a user would: the belt's background
learned from frames of the empty belt (``--belt-image``), then ``--json`` on the frames. The
detections are scored against the renderer's truth.

    python -m studies.bench.frame_sweep [-o DIR] [--cases a,b] [--frames N] [--json F]

Columns: ``found`` reportable lumps hit (a lump is reportable when its visible area is at
least the run's ``--min-area``), ``false`` detections on no lump, ``split`` extra detections
on a lump already hit, ``p95`` the centroid error's 95th percentile (px) over complete lumps
hit once (``max`` the largest), the exit status, ``tb`` whether a traceback was printed,
``blur est.`` the range of the command's ``motion_blur_px_estimated`` over the frames (and how
many had none), ``ms`` the median per-frame time the command reports, ``s`` the command's wall time, and the
command's last words. A case is *silent* when it exits 0 with a wrong answer: fewer than 90 %
found, more false lumps than frames, more splits than a tenth of the lumps, or p95 above
1 px.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

BELT_FRAMES = 6           # empty-belt frames the background is learned from
BELT_SEED0 = 5000
DEFAULT_MIN_AREA = 8000.0
SILENT = {"found": 0.9, "split": 0.1, "p95_px": 1.0}


@dataclass
class Case:
    """One plant: the camera (``size`` (w, h), focal length scaled with the width so the same
    belt fills the view; ``dist`` the lens), the look of its frames (``look``: Appearance
    fields) and of the belt frames it learns from (``belt_look``: changes from ``look``),
    how lumps are placed (``render``: render_belt_frame keywords), per-frame light gains
    (``gains``: a range, frames and belt frames alike), how frames are written (``bits``,
    ``colour``) and the command's options (``options``; ``learn``: with --belt-image)."""

    what: str
    size: tuple[int, int] = (2592, 2048)
    dist: tuple = (-0.06, 0.10, 2e-4, -1e-4, 0.0)
    look: dict = field(default_factory=dict)
    belt_look: dict = field(default_factory=dict)
    render: dict = field(default_factory=dict)
    gains: tuple[float, float] | None = None
    colour: bool = False
    bits: int = 8
    learn: bool = True
    options: tuple = ()
    frames: int | None = None     # at most this many lump frames (slow to render)
    focal: float = 1.0            # focal length relative to the reference lens's


PLACE = {"n_lumps": 12, "touching_fraction": 0.1}
CASES = {
    "reference": Case("the benchmark's default belt and camera"),
    "sensor1280": Case("1280×1024 sensor", size=(1280, 1024)),
    "sensor640": Case("640×480 sensor", size=(640, 480)),
    "sensor640-minarea": Case("640×480, --min-area 1500", size=(640, 480),
                              options=("--min-area", "1500")),
    "sensor4096": Case("4096×3000 sensor", size=(4096, 3000)),
    "sensor1921": Case("1921×1081 (odd sizes, a cropped ROI)", size=(1921, 1081)),
    "barrel": Case("strong barrel lens k1 −0.5, k2 0.2", dist=(-0.5, 0.2, 0.0, 0.0, 0.0)),
    "small": Case("lumps 10–30 mm (default --min-area)",
                  render={"n_lumps": 40, "size_range_mm": (10.0, 30.0)}),
    "small-minarea": Case("lumps 10–30 mm, --min-area 400",
                          render={"n_lumps": 40, "size_range_mm": (10.0, 30.0)},
                          options=("--min-area", "400")),
    "big": Case("lumps 300–500 mm", render={"n_lumps": 4, "size_range_mm": (300.0, 500.0),
                                           "touching_fraction": 0.0}),
    "big-wide": Case("lumps 300–500 mm under a lens of half the focal length (0.54 mm/px)",
                     focal=0.5, render={"n_lumps": 5, "size_range_mm": (300.0, 500.0),
                                        "touching_fraction": 0.0, "belt_half_width_mm": 550.0}),
    "crowded": Case("40 lumps, 40 % touching, 60–150 mm, 2 px apart",
                    render={"n_lumps": 40, "touching_fraction": 0.4, "gap_px": 2.0,
                            "size_range_mm": (60.0, 150.0)}, frames=3),
    "empty": Case("empty belt", render={"n_lumps": 0}),
    "dark-belt-light-lumps": Case("dark belt (60), light lumps only (150–230)",
                                  look={"belt_level": 60.0, "belt_mottle": 1.5,
                                        "belt_grain": 1.2, "coal_level": (150.0, 200.0),
                                        "gangue_level": (170.0, 230.0)}),
    "saturated": Case("belt over-exposed (saturated at 255)", look={"belt_level": 290.0}),
    "noise": Case("sensor noise σ 12", look={"noise_sigma": 12.0}),
    "blur": Case("motion blur 37 px (500 mm/s, 20 ms), not told: measured from the frames "
                 "(round 11: flagged, exit 3)", look={"exposure_ms": 20.0}),
    "blur-told": Case("motion blur 37 px, the command told it (--motion-blur-px)",
                      look={"exposure_ms": 20.0}, options=("--motion-blur-px", "37")),
    "vignetting": Case("vignetting 70 %, light gradient 50 %",
                       look={"vignetting": 0.7, "illumination_gradient": 0.5}),
    "seams": Case("4 seams across the belt per frame", look={"belt_seams": 4}),
    "streaks": Case("6 water streaks, not on the learned belt", look={"belt_streaks": 6},
                    belt_look={"belt_streaks": 0}),
    "streaks-learned": Case("6 water streaks, on the learned belt too",
                            look={"belt_streaks": 6}),
    "flicker": Case("lamp flicker: light ± 10 % frame to frame", gains=(0.9, 1.1)),
    "bands": Case("rolling-shutter bands ± 8 % (50 Hz lamp)", look={"flicker_rows": 0.08}),
    "darker": Case("light 20 % lower than when the belt was learned",
                   look={"light_gain": 0.8}, belt_look={"light_gain": 1.0}),
    "brighter": Case("light 20 % higher than when the belt was learned",
                     look={"light_gain": 1.2}, belt_look={"light_gain": 1.0}),
    "colour": Case("colour frames (BGR)", colour=True),
    "16bit": Case("16-bit frames", bits=16),
    "belt-edge": Case("belt edges and the conveyor frame in view, belt sways ± 8 mm",
                      look={"belt_edge_mm": 230.0, "belt_sway_mm": 8.0},
                      render={"belt_half_width_mm": 215.0}),
    "no-belt-images": Case("no --belt-image (belt from each frame), uneven light",
                           look={"vignetting": 0.3, "illumination_gradient": 0.35},
                           learn=False),
}


def camera_of(case: Case):
    """The reference camera's view on another sensor: fx scaled with the width."""
    from perception.camera import DEFAULT_FOCAL_PX, Camera
    w, h = case.size
    f = DEFAULT_FOCAL_PX * w / 2592 * case.focal
    return Camera(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), case.dist, (w, h))


def _appearance(case: Case, changes: dict, gain_rng) -> object:
    from perception.render import Appearance
    look = Appearance(**{**case.look, **changes})
    if case.gains is not None:
        look = replace(look, light_gain=float(gain_rng.uniform(*case.gains)))
    return look


def _write(path: Path, frame, case: Case) -> None:
    import cv2
    img = frame.colour if case.colour else frame.image
    if case.bits == 16:
        img = img.astype(np.uint16) * 257
    cv2.imwrite(str(path), img)


def render_case(case: Case, folder: Path, frames: int, seed0: int = 0):
    """Write the case's belt and lump frames as PNG into ``folder``; their truths."""
    from perception.render import ColourLook, render_belt_frame
    camera = camera_of(case)
    colour = ColourLook() if case.colour else None
    gain_rng = np.random.default_rng(99)
    belts = []
    if case.learn:
        for i in range(BELT_FRAMES):
            look = _appearance(case, case.belt_look, gain_rng)
            f = render_belt_frame(BELT_SEED0 + i, 0, camera=camera, appearance=look,
                                  colour=colour, **{k: v for k, v in case.render.items()
                                                    if k == "belt_half_width_mm"})
            belts.append(folder / f"belt_{i:02d}.png")
            _write(belts[-1], f, case)
    truths, paths = [], []
    for i in range(frames):
        look = _appearance(case, {}, gain_rng)
        f = render_belt_frame(seed0 + i, camera=camera, appearance=look, colour=colour,
                              **{**PLACE, **case.render})
        paths.append(folder / f"frame_{i:02d}.png")
        _write(paths[-1], f, case)
        truths.append(f)
    return belts, paths, truths


def run_detect(belts, paths, options=(), timeout_s: float = 900.0) -> dict:
    """``sortcal detect FRAMES --json [--belt-image B]...``: exit, records, stderr, seconds."""
    cmd = [sys.executable, "-m", "calib.cli", "detect", *map(str, paths), "--json", *options]
    for b in belts:
        cmd += ["--belt-image", str(b)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"exit": None, "records": [], "stderr": "hang: timed out", "s": timeout_s}
    records = []
    for line in p.stdout.splitlines():
        try:
            doc = json.loads(line)
        except ValueError:
            continue
        if "detections" in doc:
            records.append(doc)
    return {"exit": p.returncode, "records": records, "stderr": p.stderr,
            "s": time.perf_counter() - t0}


def _truth_of(frame, d: dict) -> int:
    """Index of the lump a detection lies on (its centroid's label, else the commonest label
    within half its radius), −1 for none."""
    h, w = frame.labels.shape
    u, v = int(round(d["u"])), int(round(d["v"]))
    if 0 <= u < w and 0 <= v < h and frame.labels[v, u]:
        return int(frame.labels[v, u]) - 1
    r = max(1, int(d["radius_px"] / 2))
    win = frame.labels[max(0, v - r):v + r + 1, max(0, u - r):u + r + 1]
    win = win[win > 0]
    return int(np.bincount(win).argmax()) - 1 if win.size else -1


def score(truths, records, min_area: float) -> dict:
    """found / reportable (and ``in_view``: every visible lump), false, split, merged (a
    detection more than 1.5 × its lump's visible area: it took in a neighbour) and the
    centroid errors of complete lumps hit once."""
    found = reportable = false = split = merged = in_view = 0
    errors = []
    for frame, rec in zip(truths, records, strict=False):
        hits: dict[int, list[dict]] = {}
        for d in rec["detections"]:
            k = _truth_of(frame, d)
            if k < 0:
                false += 1
            else:
                hits.setdefault(k, []).append(d)
        area = np.bincount(frame.labels.ravel(), minlength=len(frame.lumps) + 1)[1:]
        for t in frame.lumps:
            in_view += int(t.visible)
            if t.visible and area[t.index] >= min_area:
                reportable += 1
                found += int(t.index in hits)
        for k, ds in hits.items():
            split += len(ds) - 1
            merged += sum(int(d["area_px"] > 1.5 * area[k]) for d in ds)
            t = frame.lumps[k]
            if len(ds) == 1 and not t.cut:
                errors.append(float(np.hypot(ds[0]["u"] - t.centroid_px[0],
                                             ds[0]["v"] - t.centroid_px[1])))
    e = np.asarray(errors)
    return {"found": found, "reportable": reportable, "in_view": in_view, "false": false,
            "split": split, "merged": merged,
            "p95_px": float(np.percentile(e, 95)) if e.size else None,
            "max_px": float(e.max()) if e.size else None, "n_centroid": int(e.size)}


def verdict(r: dict, frames: int) -> str:
    """``traceback``, ``hang``, ``refused`` (2), ``flagged`` (3), ``silent`` or ``ok``."""
    if r["traceback"]:
        return "traceback"
    if r["exit"] is None:
        return "hang"
    if r["exit"] == 2:
        return "refused"
    if r["exit"] != 0:
        return "flagged"
    wrong = (r["reportable"] and r["found"] < SILENT["found"] * r["reportable"]
             or r["false"] > frames
             or r["split"] + r["merged"] > SILENT["split"] * max(r["reportable"], 1)
             or (r["p95_px"] or 0.0) > SILENT["p95_px"])
    return "silent" if wrong else "ok"


def sweep_case(case: Case, folder: Path, frames: int) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    belts, paths, truths = render_case(case, folder, frames)
    run = run_detect(belts, paths, case.options)
    opts = list(case.options)
    min_area = float(opts[opts.index("--min-area") + 1]) if "--min-area" in opts else \
        DEFAULT_MIN_AREA
    r = score(truths if run["exit"] == 0 else [], run["records"], min_area)
    r["in_view"] = sum(int(t.visible) for f in truths for t in f.lumps)
    said = [ln for ln in run["stderr"].splitlines() if ln.strip()]
    ms = [rec["ms"] for rec in run["records"]]
    blur = [rec["motion_blur_px_estimated"] for rec in run["records"]
            if rec.get("motion_blur_px_estimated") is not None]
    r["blur_px"] = [min(blur), max(blur)] if blur else None
    r["blur_unmeasured"] = len(run["records"]) - len(blur)
    r.update(exit=run["exit"], traceback="Traceback" in run["stderr"],
             ms=float(np.median(ms)) if ms else None, s=round(run["s"], 1),
             said=said[-1][:200] if said else "", warnings=[s for s in said if "warn" in s.lower()])
    r["verdict"] = verdict(r, len(truths))
    return r


def _fmt(x, spec=".3f"):
    return "–" if x is None else format(x, spec)


def table_row(name: str, r: dict) -> str:
    return (f"| {name} | {r['found']}/{r['reportable']} ({r['in_view']}) | {r['false']} | "
            f"{r['split']} | {r['merged']} | "
            f"{_fmt(r['p95_px'])} / {_fmt(r['max_px'])} | {r['exit']} | {int(r['traceback'])} "
            f"| {_blur(r)} | {_fmt(r['ms'], '.0f')} | {r['s']} | {r['verdict']} "
            f"| {r['said'][:90]} |")


def _blur(r: dict) -> str:
    """The range of the command's estimated motion blur, and how many images had none."""
    span = "–" if r["blur_px"] is None else f"{r['blur_px'][0]:.1f}–{r['blur_px'][1]:.1f}"
    return span + (f" ({r['blur_unmeasured']} none)" if r["blur_unmeasured"] else "")


HEADER = ("| case | found (in view) | false | split | merged | centroid p95 / max px | exit | tb "
          "| blur est. px | ms/frame | s | verdict | last words |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", type=Path, help="folder for the frames (default: a "
                    "temporary one, removed)")
    ap.add_argument("--cases", help="comma-separated case names (default: all)")
    ap.add_argument("--frames", type=int, default=6, help="lump frames per case (default 6)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    names = list(CASES) if not args.cases else args.cases.split(",")
    unknown = [n for n in names if n not in CASES]
    if unknown:
        ap.error(f"unknown cases {unknown}: {', '.join(CASES)}")
    out = args.out or Path(tempfile.mkdtemp(prefix="frame_sweep_"))
    results = {}
    print(HEADER, flush=True)
    try:
        for name in names:
            case_dir = out / name
            if case_dir.exists():
                shutil.rmtree(case_dir)
            case = CASES[name]
            results[name] = sweep_case(case, case_dir, min(args.frames, case.frames or args.frames))
            print(table_row(name, results[name]), flush=True)
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
