"""Streams unlike ours through ``sortcal replay --picks`` (round 9, streams10): each scenario is
a simulated stream (``studies.stream``) changed the way another line's stream differs — counters
that jump, reset, wrap at 16 or 24 bits or count down, clocks that repeat, pause, drift or stand
off the encoder, frames out of order or sent twice, bursts of blobs, NaN / inf / empty cells,
CRLF, a BOM, a file cut mid-line, belts from 1 mm/s to 8 m/s — and the command's exit status,
its picks against the simulator's truth and its last words are tabled.

    python -m studies.bench.stream_sweep -o DIR [--only NAME ...] [--json FILE]

A scenario changes the stream only, so where the truth's belt would change with it (a counter
reset, a slipping encoder) the judge refuses the pair as "not one run" (exit 2): those are
measured on their targets (``targets`` column), not their picks.
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

M32 = 1 << 32


def _base(out: Path, name: str, cal=None, **kw) -> Path:
    from studies.stream import StreamConfig, simulate_stream, write_stream
    d = out / name
    if d.exists():
        shutil.rmtree(d)
    write_stream(simulate_stream(StreamConfig(**{"lumps": 300, **kw}), cal=cal), d)
    return d


def _copy(src: Path, dst: Path, text: str | None = None) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("truth.csv", "belt.csv", "calibration.json", "stream.csv"):
        shutil.copy(src / f, dst / f)
    if text is not None:
        (dst / "stream.csv").write_bytes(text.encode("utf-8"))
    return dst


def _frames(src: Path):
    lines = (src / "stream.csv").read_text().splitlines()
    frames: dict = {}
    for ln in lines[1:]:
        r = ln.split(",")
        frames.setdefault(int(r[0]), []).append(r)
    return lines[0], frames


def _emit(src, dst, header, frames_list):
    text = "\n".join([header] + [",".join(r) for f in frames_list for r in f]) + "\n"
    return _copy(src, dst, text)


def _per_row(src, dst, change):
    """Every row changed by ``change(frame_number, row)`` (a list, changed in place)."""
    header, fr = _frames(src)
    out = []
    for k in sorted(fr):
        f = [list(r) for r in fr[k]]
        for r in f:
            change(k, r)
        out.append(f)
    return _emit(src, dst, header, out)


def _select(src, dst, keys_of):
    """The frames ``keys_of(sorted frame numbers)`` lists, in its order."""
    header, fr = _frames(src)
    return _emit(src, dst, header, [fr[k] for k in keys_of(sorted(fr))])


def _burst(src, dst, frames, n, r_px, seed=1):
    """``n`` spurious blobs (truth −1) added to each of ``frames``."""
    rng = np.random.default_rng(seed)
    header, fr = _frames(src)
    out = []
    for k in sorted(fr):
        f = [list(r) for r in fr[k] if r[3] != "" or k not in frames]
        if k in frames:
            b = fr[k][0]
            f += [[b[0], b[1], b[2], f"{rng.uniform(300, 2300):.3f}", f"{rng.uniform(100, 1950):.3f}",
                   f"{rng.uniform(*r_px):.3f}", f"{rng.uniform(10, 40):.2f}", "gangue", "-1"]
                  for _ in range(n)]
        out.append(f)
    return _emit(src, dst, header, out)


def _subsample(src, dst, step_of_k):
    header, fr = _frames(src)
    keys = sorted(fr)
    chosen, k = [], 0
    while k < len(keys):
        chosen.append(fr[keys[k]])
        k += max(1, int(step_of_k(k, len(keys))))
    return _emit(src, dst, header, chosen)


def _counting_down(src, dst):
    """The encoder counts down as the belt runs: X_C and Y_C of the calibration turned round."""
    _per_row(src, dst, lambda k, r: r.__setitem__(2, str(-int(r[2]) % M32)))
    cal = json.loads((src / "calibration.json").read_text())
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    cal["belt_to_robot"] = (np.array(cal["belt_to_robot"]) @ flip).tolist()
    cal["camera_to_belt"] = (flip @ np.array(cal["camera_to_belt"])).tolist()
    (dst / "calibration.json").write_text(json.dumps(cal))
    for name, neg in (("truth.csv", ("x_belt", "y_belt")), ("belt.csv", ("travel_mm",))):
        with open(src / name, newline="") as fh:
            rows = list(csv.DictReader(fh))
        for r in rows:
            r["encoder"] = str(-int(r["encoder"]) % M32)
            for c in neg:
                r[c] = repr(-float(r[c]))
        with open(dst / name, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return dst


def _set(col, value, frames):
    return lambda k, r: r.__setitem__(col, value) if k in frames else None


def scenarios(out: Path) -> dict:
    """name → (function making its folder from the bases, what it is)."""
    from studies.stream import truth_calibration

    def bits(n):
        cal = truth_calibration(0)
        cal.encoder_bits = n
        return lambda name: _base(out, name, cal=cal, encoder_start=(1 << n) - 20000)

    b7 = lambda: out / "b7"                                     # noqa: E731
    b30 = lambda: out / "b30"                                   # noqa: E731
    text = lambda: (out / "b7" / "stream.csv").read_text()      # noqa: E731

    def stale(k, r, last={}):                                   # noqa: B006 (a running value)
        if k in (100, 101, 200, 300, 301, 302, 400):
            r[2] = last["e"]
        last["e"] = r[2]

    def gap(a, b):
        return lambda n: _select(b7(), out / n, lambda ks: [k for k in ks if not a <= k < b])

    def latch(counts):
        late = lambda k, r: r.__setitem__(2, str((int(r[2]) - counts) % M32))   # noqa: E731
        return lambda n: _per_row(b7(), out / n, late)

    def fps_drift(n):
        return _subsample(b30(), out / n, lambda k, m: 1 + 5 * k / m)

    def fps_irregular(n, rng=np.random.default_rng(5)):         # noqa: B008
        return _subsample(b30(), out / n, lambda k, m: rng.integers(1, 8))

    table = {
        "steady 0.5 m/s, 7 fps (reference)": lambda n: _copy(b7(), out / n),
        "16-bit counter wrapping": bits(16),
        "24-bit counter wrapping": bits(24),
        "encoder counting down (X_C upstream)": lambda n: _counting_down(b7(), out / n),
        "stale latch (a missed packet) x7": lambda n: _per_row(b7(), out / n, stale),
        "camera latches 10 ms late (5 mm)": latch(100),
        "camera latches 20 ms late (10 mm)": latch(200),
        "camera latches 40 ms late (20 mm)": latch(400),
        "camera latches 10 ms early": latch(-100),
        "t_s repeats for 6 frames": lambda n: _per_row(b7(), out / n, lambda k, r: r.__setitem__(
            1, "28.428571") if 200 <= k <= 205 else None),
        "t_s back by 0.2 s once": lambda n: _per_row(b7(), out / n, lambda k, r: r.__setitem__(
            1, f"{float(r[1]) - 0.2:.6f}") if k == 250 else None),
        "frames pause 3 s": gap(200, 221),
        "frames pause 10 s": gap(200, 270),
        "frame rate drifts 30 → 5 fps": fps_drift,
        "frame intervals irregular (1–7 of 30 fps)": fps_irregular,
        "frames out of order": lambda n: _select(b7(), out / n,
                                                 lambda ks: ks[:300] + [301, 300] + ks[302:]),
        "a frame sent twice (adjacent)": lambda n: _select(b7(), out / n,
                                                           lambda ks: ks[:301] + ks[300:]),
        "a frame sent again later": lambda n: _select(b7(), out / n,
                                                      lambda ks: ks[:305] + [300] + ks[305:]),
        "250 blobs in one frame": lambda n: _burst(b7(), out / n, {200}, 250, (20, 60)),
        "1000 blobs in 5 frames (a flicker)": lambda n: _burst(b7(), out / n, set(range(200, 205)),
                                                               1000, (5, 20)),
        "NaN in u, 10 frames": lambda n: _per_row(b7(), out / n, _set(3, "nan", range(150, 160))),
        "inf height, 10 frames": lambda n: _per_row(b7(), out / n, _set(6, "inf", range(150, 160))),
        "empty radius, 10 frames": lambda n: _per_row(b7(), out / n, _set(5, "", range(150, 160))),
        "empty class, 200 frames": lambda n: _per_row(b7(), out / n, _set(7, "", range(100, 300))),
        "empty encoder, one frame": lambda n: _per_row(b7(), out / n, _set(2, "", {150})),
        "NaN t_s, one frame": lambda n: _per_row(b7(), out / n, _set(1, "nan", {150})),
        "CRLF + BOM": lambda n: _copy(b7(), out / n, "\ufeff" + text().replace("\n", "\r\n")),
        "ends mid-line": lambda n: _copy(b7(), out / n, text()[:-25]),
        "no final newline": lambda n: _copy(b7(), out / n, text().rstrip("\n")),
        "belt 1 mm/s (10 lumps)": lambda n: _base(out, n, lumps=10, belt_speed_mm_s=1.0),
        "belt 3 m/s, 30 fps": lambda n: _base(out, n, belt_speed_mm_s=3000.0, fps=30.0),
        "belt 5 m/s, 30 fps": lambda n: _base(out, n, belt_speed_mm_s=5000.0, fps=30.0),
        "belt 8 m/s, 60 fps": lambda n: _base(out, n, belt_speed_mm_s=8000.0, fps=60.0),
    }
    return table


def run_one(d: Path) -> dict:
    """``sortcal replay CAL STREAM -o TARGETS --picks PICKS`` on a folder; its figures."""
    for f in ("targets.csv", "picks.csv"):
        (d / f).unlink(missing_ok=True)
    p = subprocess.run([sys.executable, "-m", "calib.cli", "replay", str(d / "calibration.json"),
                        str(d / "stream.csv"), "-o", str(d / "targets.csv"), "--picks",
                        str(d / "picks.csv"), "--truth", str(d)], capture_output=True, text=True,
                       timeout=900)
    picks = []
    if (d / "picks.csv").exists():
        with open(d / "picks.csv", newline="") as fh:
            picks = [r["outcome"] for r in csv.DictReader(fh)]
    targets = None
    if (d / "targets.csv").exists():
        targets = sum(1 for _ in open(d / "targets.csv")) - 1
    said = [ln for ln in p.stderr.splitlines() if ln.startswith("sortcal")]
    return {"exit": p.returncode, "traceback": "Traceback" in p.stderr, "targets": targets,
            "picks": len(picks), "success": picks.count("success"), "miss": picks.count("miss"),
            "said": said[-1] if said else "", "warnings": [s for s in said if "WARNING" in s]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", required=True, type=Path, help="folder for the streams")
    ap.add_argument("--only", nargs="*", help="scenario names (substrings)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    _base(args.out, "b7")
    _base(args.out, "b30", fps=30.0)
    results = {}
    for i, (name, make) in enumerate(scenarios(args.out).items()):
        if args.only and not any(s in name for s in args.only):
            continue
        d = make(f"s{i:02d}")
        r = run_one(d)
        results[name] = r
        print(f"{name:45s} exit {r['exit']} tb {int(r['traceback'])} targets {r['targets']} picks "
              f"{r['picks']} ok {r['success']} miss {r['miss']} | {r['said'][:160]}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
