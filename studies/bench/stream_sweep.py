"""Streams unlike ours through ``sortcal replay --picks`` (round 9, streams10): each scenario is
a simulated stream (``studies.stream``) changed the way another line's stream differs — counters
that jump, reset, wrap at 16 or 24 bits or count down, clocks that repeat, pause, drift or stand
off the encoder, frames out of order or sent twice, bursts of blobs, NaN / inf / empty cells,
CRLF, a BOM, a file cut mid-line, belts from 1 mm/s to 8 m/s — and the command's exit status,
its picks against the simulator's truth and its last words are tabled.

    python -m studies.bench.stream_sweep -o DIR [--only NAME ...] [--json FILE] [--tree DIR]

``--tree DIR`` runs the command from another checkout's packages (``PYTHONPATH=DIR``: e.g. main,
for a before column); the streams are made by this tree's generator either way.

A scenario changes the stream only, so where the truth's belt would change with it (a counter
reset, a slipping encoder) the judge refuses the pair as "not one run" (exit 2): those (named
in :data:`TARGETS_ONLY`) run as plain ``sortcal replay`` and are measured on their targets: the
lumps their targets' sightings came from (``truth_id``), targets sharing a lump (``twice``).
Round 10 (streams12) added the second half of the table (from "counter reset").
"""
from __future__ import annotations

import csv
import gzip
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

M32 = 1 << 32
W_PX, H_PX = 2592, 2048          # the simulated camera's image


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


def _encoders(src, dst, new_encoder):
    """Each frame's reading replaced by ``new_encoder(frame_number, reading)``."""
    return _per_row(src, dst, lambda k, r: r.__setitem__(2, str(new_encoder(k, int(r[2])) % M32)))


def _interleaved(a, b, dst):
    """Two cameras' frames on one frame counter, in time order (b's clock half a frame later)."""
    ha, fa = _frames(a)
    _, fb = _frames(b)
    dt = float(fa[sorted(fa)[1]][0][1]) - float(fa[sorted(fa)[0]][0][1])
    rows = [(float(f[0][1]), f) for f in fa.values()]
    for f in fb.values():
        g = [list(r) for r in f]
        for r in g:
            r[1] = f"{float(r[1]) + dt / 2:.6f}"
            r[-1] = "-1"                 # not a lump of a's truth
        rows.append((float(g[0][1]), g))
    rows.sort(key=lambda p: p[0])
    out = []
    for n, (_, f) in enumerate(rows):
        out.append([[str(n)] + r[1:] for r in f])
    return _emit(a, dst, ha, out)


def _border_only(src, dst):
    """Only the detections whose box ``u ± radius`` touches the image's edge (a mask that
    lost every lump's middle: each blob is cut by the border)."""
    header, fr = _frames(src)
    out = []
    for k in sorted(fr):
        f = [r for r in fr[k] if r[3] != "" and (float(r[3]) - float(r[5]) < 1
                                                 or float(r[3]) + float(r[5]) > W_PX - 2)]
        out.append(f or [fr[k][0][:3] + [""] * (len(fr[k][0]) - 3)])
    return _emit(src, dst, header, out)


def _empty_first(src, dst, n_frames):
    """No detection in the first ``n_frames`` frames (an empty belt), then the stream."""
    header, fr = _frames(src)
    out = []
    for k in sorted(fr):
        f = fr[k]
        out.append([f[0][:3] + [""] * (len(f[0]) - 3)] if k < n_frames else f)
    return _emit(src, dst, header, out)


def _slip(k, e, start=200, end=260, under=0.3, base={}):          # noqa: B006 (running values)
    """A slipping wheel: the counter under-counts by ``under`` over frames [start, end) and
    keeps the loss."""
    if k == start:
        base["e0"] = e
    if start <= k < end:
        base["e1"] = e
        return base["e0"] + int((1 - under) * (e - base["e0"]))
    if k >= end:
        return e - int(under * (base["e1"] - base["e0"]))
    return e


def _bytes(src, dst, data: bytes):
    _copy(src, dst)
    (dst / "stream.csv").write_bytes(data)
    return dst


def _rows_twice(src, dst, frames):
    """Every row of ``frames`` sent twice (each right after itself)."""
    header, fr = _frames(src)
    return _emit(src, dst, header, [[r for r in fr[k] for _ in range(2 if k in frames else 1)]
                                    for k in sorted(fr)])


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
    table.update(_round10(out, b7, text, latch))
    return table


def _round10(out: Path, b7, text, latch) -> dict:
    """The second sweep's streams (round 10, streams12)."""
    return {
        "counter reset to 0 at frame 300": lambda n: _encoders(b7(), out / n, lambda k, e, z={}: (
            e - z.setdefault("e", e)) if k >= 300 else e),
        "counter jumps +10^6 counts at frame 300": lambda n: _encoders(
            b7(), out / n, lambda k, e: e + 10**6 if k >= 300 else e),
        "slipping encoder (30 % under, 60 frames)": lambda n: _encoders(b7(), out / n, _slip),
        "t_s in milliseconds": lambda n: _per_row(b7(), out / n, lambda k, r: r.__setitem__(
            1, f"{1000 * float(r[1]):.3f}")),
        "clock steps forward 30 s (NTP) at frame 400": lambda n: _per_row(
            b7(), out / n, lambda k, r: r.__setitem__(1, f"{float(r[1]) + 30:.6f}") if k >= 400
            else None),
        "clock steps back 2 s (NTP) at frame 400": lambda n: _per_row(
            b7(), out / n, lambda k, r: r.__setitem__(1, f"{float(r[1]) - 2:.6f}") if k >= 400
            else None),
        "camera latches 5 ms late (2.5 mm)": latch(50),
        "camera latches 7 ms late (3.5 mm)": latch(70),
        "two cameras interleaved (one frame counter)": lambda n: _interleaved(
            b7(), _base(out, "b7s1", seed=1), out / n),
        "every row twice, 50 frames": lambda n: _rows_twice(b7(), out / n, range(400, 450)),
        "detections at the image border only": lambda n: _border_only(b7(), out / n),
        "belt stops 3 min (lumps standing in view)": lambda n: _base(
            out, n, stop_every_s=240.0, stop_s=180.0),
        "dense belt (gaps 5 mm, lumps r 30-40 mm)": lambda n: _base(
            out, n, gap_mean_mm=5.0, r_max_mm=40.0),
        "dense belt after 40 empty frames": lambda n: _empty_first(
            _base(out, "dense", gap_mean_mm=5.0, r_max_mm=40.0), out / n, 40),
        "-inf in v, 10 frames": lambda n: _per_row(b7(), out / n, _set(4, "-inf", range(150, 160))),
        "NaN encoder, one frame": lambda n: _per_row(b7(), out / n, _set(2, "nan", {150})),
        "inf t_s, one frame": lambda n: _per_row(b7(), out / n, _set(1, "inf", {150})),
        "a 1 MB class label (very long line)": lambda n: _per_row(
            b7(), out / n, _set(7, "x" * (1 << 20), {150})),
        "200 extra columns": lambda n: _copy(b7(), out / n, "\n".join(
            ln + "," * 200 for ln in text().splitlines()) + "\n"),
        "CR line ends only (old Mac)": lambda n: _copy(b7(), out / n, text().replace("\n", "\r")),
        "UTF-16 file": lambda n: _bytes(b7(), out / n, text().encode("utf-16")),
        "gzip-compressed file": lambda n: _bytes(b7(), out / n, gzip.compress(text().encode())),
    }


TARGETS_ONLY = ("counter reset", "counter jumps", "slipping encoder")


# run in the tree under test: the lumps (truth_id) each replayed target's sightings came from
_MEMBERS = """
import json, sys
from calib.calfile import load_calibration
from runtime.replay import read_stream, replay
cal = load_calibration(sys.argv[1])
st = read_stream(sys.argv[2])
res = replay(cal, st, record=True)
tid = st["truth_id"]
lumps = [sorted({int(tid[k]) for k in keys}) for keys in res["sorter"].tracker.members.values()]
ids = {t[0] for t in res["targets"]}
kept = [m for i, m in zip(res["sorter"].tracker.members, lumps) if i in ids]
print(json.dumps(kept))
"""


def _env(tree):
    """(environment, folder) to run sortcal from ``tree`` (None: this tree): ``python -m`` puts
    its working folder first on the path, so the command runs in the tree it is to test."""
    tree = Path(tree if tree is not None else Path(__file__).resolve().parents[2])
    return {**os.environ, "PYTHONPATH": str(tree)}, str(tree)


def run_one(d: Path, tree=None, targets_only: bool = False) -> dict:
    """``sortcal replay CAL STREAM -o TARGETS --picks PICKS`` on a folder; its figures
    (``targets_only``: plain ``sortcal replay``, and the targets' lumps from ``truth_id``)."""
    for f in ("targets.csv", "picks.csv"):
        (d / f).unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "calib.cli", "replay", str(d / "calibration.json"),
           str(d / "stream.csv"), "-o", str(d / "targets.csv")]
    if not targets_only:
        cmd += ["--picks", str(d / "picks.csv"), "--truth", str(d)]
    env, cwd = _env(tree)
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, cwd=cwd)
    picks = []
    if (d / "picks.csv").exists():
        with open(d / "picks.csv", newline="") as fh:
            picks = [r["outcome"] for r in csv.DictReader(fh)]
    targets = None
    if (d / "targets.csv").exists():
        targets = sum(1 for _ in open(d / "targets.csv")) - 1
    said = [ln for ln in p.stderr.splitlines() if ln.startswith("sortcal")]
    out = {"exit": p.returncode, "traceback": "Traceback" in p.stderr, "targets": targets,
           "picks": len(picks), "success": picks.count("success"), "miss": picks.count("miss"),
           "said": said[-1] if said else "", "warnings": [s for s in said if "WARNING" in s]}
    if targets_only and p.returncode in (0, 3):
        out.update(_lumps_of_targets(d, tree))
    return out


def _lumps_of_targets(d: Path, tree) -> dict:
    """Lumps of the truth with a target, lost, and seen in two targets or more (``twice``)."""
    p = subprocess.run([sys.executable, "-c", _MEMBERS, str(d / "calibration.json"),
                        str(d / "stream.csv")], capture_output=True, text=True, timeout=900,
                       env=_env(tree)[0], cwd=_env(tree)[1])
    if p.returncode:
        return {"members_error": p.stderr[-300:]}
    per_target = [[k for k in m if k >= 0] for m in json.loads(p.stdout)]
    with open(d / "truth.csv", newline="") as fh:
        lumps = {int(r["lump"]) for r in csv.DictReader(fh)}
    count: dict = {}
    for m in per_target:
        for k in set(m):
            count[k] = count.get(k, 0) + 1
    return {"lumps_found": len(count), "lumps_lost": len(lumps - set(count)),
            "twice": sum(1 for c in count.values() if c > 1),
            "spurious_targets": sum(1 for m in per_target if not m)}


def main(argv=None) -> int:
    from studies.bench.options import sweep_parser, write_results
    args = sweep_parser(__doc__, "scenario").parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    _base(args.out, "b7")
    _base(args.out, "b30", fps=30.0)
    results = {}
    for i, (name, make) in enumerate(scenarios(args.out).items()):
        if args.only and not any(s in name for s in args.only):
            continue
        d = make(f"s{i:02d}")
        r = run_one(d, args.tree, any(name.startswith(p) for p in TARGETS_ONLY))
        results[name] = r
        extra = (f" lost {r['lumps_lost']} twice {r['twice']} spurious {r['spurious_targets']}"
                 if "twice" in r else "")
        print(f"{name:45s} exit {r['exit']} tb {int(r['traceback'])} targets {r['targets']} picks "
              f"{r['picks']} ok {r['success']} miss {r['miss']}{extra} | {r['said'][:160]}",
              flush=True)
    return write_results(args, results)


if __name__ == "__main__":
    sys.exit(main())
