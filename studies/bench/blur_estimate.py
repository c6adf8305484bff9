"""The motion blur estimated from the frame itself (``perception.blur``, round 11, blur14)
against the renderer's truth (``BeltFrame.motion_blur_px``): frames rendered with
``Appearance(exposure_ms=…)`` (the demo camera: 1 ms = 1.85 px at 500 mm/s) under the named
conditions, the belt learned from empty-belt frames of the same look, ``detect_lumps`` with
the defaults, the estimate from the outlines of the lumps the image edge does not cut — as
``sortcal detect`` does. A frame is *flagged* when its estimate is above
``MAX_MOTION_BLUR_PX`` (12 px), as the command flags it (exit 3).

Four tables: the estimate's error by true blur and condition (with the centroid p95 of
complete lumps, for what the flag protects); defocus (a Gaussian optical blur, the same in
every direction: not motion blur, never flagged; σ as estimated, warned above
``DEFOCUS_SIGMA_PX``); false alarms on the perception benchmark's frames (seeds 0…, 12 lumps,
10 % touching, the belt learned from 10 frames: ``studies.bench.perception belt``); the
estimate's time per frame.

    python -m studies.bench.blur_estimate [--blur 0,3,6,10,12,13.5,20,37] [--frames 6]
        [--conditions default,uneven,dark] [--defocus 1.6,2.4,3.2] [--benchmark-frames 20]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402

import numpy as np  # noqa: E402

from studies.bench.frame_sweep import _truth_of  # noqa: E402

BELT_FRAMES = 3           # empty-belt frames each look's background is learned from
BELT_SEED0 = 5000


@dataclass
class Seen:
    """One frame: the true blur, the estimate (None: too few edges), the common σ, the
    estimate's process time (ms) and the centroid errors (px) of complete lumps hit once."""

    true_px: float
    motion_px: float | None
    sigma_px: float | None
    cpu_ms: float
    centroid_px: list[float]


def look_of(condition: str, blur_px: float | None = None, optical_sigma_px: float | None = None):
    """The named conditions with the exposure that gives ``blur_px`` on the demo camera."""
    from perception.camera import demo_camera
    from perception.render import Appearance, conditions, looking_down, motion_blur_px
    look = conditions(condition)
    if blur_px is not None:
        px_per_ms = motion_blur_px(demo_camera(), looking_down(), Appearance(exposure_ms=1.0))
        look = replace(look, exposure_ms=max(blur_px, 1e-3) / px_per_ms)
    if optical_sigma_px is not None:
        look = replace(look, optical_sigma_px=optical_sigma_px)
    return look


def observe(frame, background) -> Seen:
    """Detect, estimate the blur, score the centroids of one rendered frame."""
    from perception.blur import estimate_motion_blur
    from perception.lumps import detect_lumps
    lumps = detect_lumps(frame.image, background=background)
    c0 = time.process_time()
    est = estimate_motion_blur(frame.image, [d.contour for d in lumps if not d.border])
    cpu_ms = (time.process_time() - c0) * 1e3
    hits: dict[int, list] = {}
    for d in lumps:
        k = _truth_of(frame, {"u": d.u, "v": d.v, "radius_px": d.radius_px})
        if k >= 0 and not d.border:
            hits.setdefault(k, []).append(d)
    errors = [float(np.hypot(ds[0].u - frame.lumps[k].centroid_px[0],
                             ds[0].v - frame.lumps[k].centroid_px[1]))
              for k, ds in hits.items() if len(ds) == 1 and not frame.lumps[k].cut]
    return Seen(frame.motion_blur_px, est.motion_px, est.sigma_px, cpu_ms, errors)


def rendered(look, frames: int, seed0: int = 0, background=None) -> list[Seen]:
    """``frames`` frames of ``look`` (seeds ``seed0``…, 12 lumps, 10 % touching), the belt
    learned from ``BELT_FRAMES`` empty frames of the same look unless ``background`` given."""
    from perception.background import BeltBackground
    from perception.render import render_belt_frame
    if background is None:
        background = BeltBackground.learn([render_belt_frame(BELT_SEED0 + i, 0,
                                                             appearance=look).image
                                           for i in range(BELT_FRAMES)])
    return [observe(render_belt_frame(seed, 12, appearance=look, touching_fraction=0.1),
                    background) for seed in range(seed0, seed0 + frames)]


def flagged(seen: list[Seen]) -> int:
    from perception.cli.detect import MAX_MOTION_BLUR_PX
    return sum(s.motion_px is not None and s.motion_px > MAX_MOTION_BLUR_PX for s in seen)


def _p95(seen: list[Seen]) -> str:
    e = [x for s in seen for x in s.centroid_px]
    return f"{np.percentile(e, 95):.3f}" if e else "–"


def error_row(blur: float, condition: str, seen: list[Seen]) -> str:
    est = [s for s in seen if s.motion_px is not None]
    err = np.array([s.motion_px - s.true_px for s in est])
    figures = (f"{err.mean():+.2f} / {err.std():.2f} / {np.abs(err).max():.2f} / "
               f"{min(s.motion_px for s in est):.1f}–{max(s.motion_px for s in est):.1f}"
               if len(est) else "–")
    return (f"| {blur:g} | {condition} | {len(est)}/{len(seen)} | {figures} | "
            f"{flagged(seen)}/{len(seen)} | {_p95(seen)} |")


def defocus_row(sigma: float, condition: str, seen: list[Seen]) -> str:
    from perception.cli.detect import DEFOCUS_SIGMA_PX
    est = [s for s in seen if s.motion_px is not None]
    motion = [s.motion_px for s in est]
    sig = [s.sigma_px for s in est]
    warned = sum(s > DEFOCUS_SIGMA_PX for s in sig)
    figures = (f"{np.mean(motion):.2f} / {max(motion):.2f} | {min(sig):.2f}–{max(sig):.2f}"
               if est else "– | –")
    return (f"| {sigma:g} | {condition} | {len(est)}/{len(seen)} | {figures} | "
            f"{flagged(seen)}/{len(seen)} | {warned}/{len(seen)} | {_p95(seen)} |")


def main(argv=None) -> int:
    from studies.bench.perception import belt_model, single_core
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blur", default="0,3,6,10,12,13.5,20,37", help="true blur lengths, px")
    ap.add_argument("--frames", type=int, default=6, help="frames per blur and condition")
    ap.add_argument("--conditions", default="default,uneven,dark")
    ap.add_argument("--defocus", default="1.6,2.4,3.2",
                    help="optical Gaussian σ px (the renderer's is 0.8), at the default exposure")
    ap.add_argument("--benchmark-frames", type=int, default=20,
                    help="frames of the perception benchmark checked for false alarms")
    args = ap.parse_args(argv)
    conditions = args.conditions.split(",")
    print(single_core())
    cpu: list[float] = []
    print("\n| true blur px | conditions | estimated | error mean / sd / max abs px / range px "
          "| flagged (> 12 px) | centroid p95 px |\n|---|---|---|---|---|---|")
    for blur in (float(b) for b in args.blur.split(",")):
        for name in conditions:
            seen = rendered(look_of(name, blur), args.frames)
            cpu += [s.cpu_ms for s in seen]
            print(error_row(blur, name, seen), flush=True)
    if args.defocus:
        print("\n| optical σ px | conditions | estimated | motion mean / max px | σ estimated px "
              "| flagged | defocus warned | centroid p95 px |\n|---|---|---|---|---|---|---|---|")
        for sigma in (float(x) for x in args.defocus.split(",")):
            for name in conditions:
                seen = rendered(look_of(name, optical_sigma_px=sigma), max(2, args.frames // 2))
                print(defocus_row(sigma, name, seen), flush=True)
    if args.benchmark_frames:
        print(f"\n| benchmark frames (seeds 0–{args.benchmark_frames - 1}, true blur 1.85 px) | "
              "estimate range px | flagged |\n|---|---|---|")
        for name in conditions:
            seen = rendered(look_of(name), args.benchmark_frames, background=belt_model(name))
            cpu += [s.cpu_ms for s in seen]
            est = [s.motion_px for s in seen if s.motion_px is not None]
            span = f"{min(est):.2f}–{max(est):.2f}" if est else "–"
            print(f"| {name} | {span} ({len(est)} of {len(seen)}) | {flagged(seen)} |", flush=True)
    load = os.getloadavg()[0]
    print(f"\nestimate's process time per 2592×2048 frame: median {np.median(cpu):.2f} ms, "
          f"least {min(cpu):.2f} ms, 95th percentile {np.percentile(cpu, 95):.2f} ms over "
          f"{len(cpu)} frames (load {load:.1f} at the end)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
