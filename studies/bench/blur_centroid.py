"""Centroid error vectors (du, dv) against the renderer's truth under motion blur (round 10,
blur13): frames rendered with ``Appearance(exposure_ms=…)`` (the demo camera: 1 ms = 1.85 px
at 500 mm/s), the belt learned from 6 empty-belt frames, ``detect_lumps`` with the defaults;
complete lumps, single and in touching pairs. Prints per blur n, mean and sd of du and dv,
and the p95 / max of |error| — a shift along the motion (+u) shows as a mean du, scatter as
its sd. ``python -m studies.bench.blur_centroid [--blur 0,10,12,13.5,20,37] [--frames 18]``."""
from __future__ import annotations

import argparse

import numpy as np

from studies.bench.frame_sweep import _truth_of


def error_vectors(blur_px: float, frames: int) -> dict[str, np.ndarray]:
    """(du, dv) rows of complete lumps hit once: ``single`` and ``touching``."""
    from perception.background import BeltBackground
    from perception.lumps import detect_lumps
    from perception.render import render_belt_frame
    from studies.bench.blur_estimate import look_of
    look = look_of("default", blur_px)
    belts = [render_belt_frame(1000 + i, 0, appearance=look).image for i in range(6)]
    background = BeltBackground.learn(belts)
    rows: dict[str, list] = {"single": [], "touching": []}
    for seed in range(frames):
        frame = render_belt_frame(seed, 12, appearance=look, touching_fraction=0.1)
        hits: dict[int, list] = {}
        for d in detect_lumps(frame.image, background=background):
            k = _truth_of(frame, {"u": d.u, "v": d.v, "radius_px": d.radius_px})
            if k >= 0 and not d.border:
                hits.setdefault(k, []).append(d)
        for k, ds in hits.items():
            t = frame.lumps[k]
            if len(ds) == 1 and not t.cut:
                rows["single" if t.touching is None else "touching"].append(
                    (ds[0].u - t.centroid_px[0], ds[0].v - t.centroid_px[1]))
    return {k: np.array(v).reshape(-1, 2) for k, v in rows.items()}


def summary(e: np.ndarray) -> str:
    if not len(e):
        return "–"
    r = np.hypot(*e.T)
    return (f"{len(e)} / {e[:, 0].mean():+.3f} / {e[:, 0].std():.3f} / {e[:, 1].std():.3f} / "
            f"{np.percentile(r, 95):.3f} · {r.max():.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blur", default="0,10,12,13.5,20,37", help="blur lengths, px")
    ap.add_argument("--frames", type=int, default=18, help="lump frames per blur (default 18)")
    args = ap.parse_args(argv)
    print("| blur px | single: n / mean du / sd du / sd dv / p95 · max px | all complete lumps |")
    print("|---|---|---|")
    for blur in (float(b) for b in args.blur.split(",")):
        e = error_vectors(blur, args.frames)
        print(f"| {blur:g} | {summary(e['single'])} | "
              f"{summary(np.concatenate([e['single'], e['touching']]))} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
