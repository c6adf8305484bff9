"""Benchmarks of the perception goals, measured on rendered images against their ground truth.

    python -m studies.bench.perception all            # belt, fps, centroid, classifier, charuco
    python -m studies.bench.perception belt [--frames 40 --touching 0.1 --background learned
                                             --seed0 0]
    python -m studies.bench.perception fps [--frames 20 --repeats 5]
    python -m studies.bench.perception centroid [--frames 60]
    python -m studies.bench.perception classifier [--frames 60]
    python -m studies.bench.perception charuco [--views 15 --runs 5]
    python -m studies.bench.perception train-classifier   # writes perception/models/lump_classifier.json
    python -m studies.bench.perception colour [--frames 30 --quality 75]   # colour and JPEG

Timing runs on one core: OpenCV single-threaded and OPENBLAS_NUM_THREADS=1 (the load average
is printed with the figures: other jobs on a shared machine slow it down).
Seeds: test frames use seeds 0…, training frames 1000…, so the classifier is never scored
on the frames it was fitted on.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

TRAIN_SEED0 = 1000
LUMPS_PER_FRAME = 12      # lumps attempted per frame (≈ 8 land in view)


def single_core() -> str:
    """Run OpenCV single-threaded (with OPENBLAS_NUM_THREADS=1 the process then computes on
    one core at a time). Not pinned to a CPU: on a shared machine, pinning to a busy CPU
    measured the other job, not this one. Returns a note with the load average."""
    import cv2
    cv2.setNumThreads(1)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return (f"single thread (cv2.setNumThreads(1)), {os.cpu_count()} CPUs, "
            f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at start")


def bench_fps(frames: int = 20, repeats: int = 5, lumps: int = LUMPS_PER_FRAME) -> dict:
    """Per-frame time of detect_lumps + classification on full-size 2592×2048 frames
    (already in memory, as from the camera driver: no file decoding)."""
    from perception.classify import default_classifier
    from perception.lumps import detect_lumps
    from perception.render import render_belt_frame
    note = single_core()
    clf = default_classifier()
    images = [render_belt_frame(seed, lumps).image for seed in range(frames)]
    detect_lumps(images[0], classifier=clf)          # warm-up
    times, cpu_times, counts = [], [], []
    for _ in range(repeats):
        for img in images:
            c0, t0 = time.process_time(), time.perf_counter()
            lumps = detect_lumps(img, classifier=clf)
            times.append((time.perf_counter() - t0) * 1e3)
            cpu_times.append((time.process_time() - c0) * 1e3)
            counts.append(len(lumps))
    t = np.array(times)
    return {"benchmark": "fps", "image_size": list(images[0].shape[::-1]), "frames": frames,
            "repeats": repeats, "lumps_per_frame_mean": float(np.mean(counts)),
            "median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
            "max_ms": float(t.max()), "fps_at_median": float(1e3 / np.median(t)),
            "cpu_median_ms": float(np.median(cpu_times)),
            "cpu_p90_ms": float(np.percentile(cpu_times, 90)),
            "goal_ms": 44.0, "goal_met": bool(np.median(t) <= 44.0), "threads": note}


def bench_centroid(frames: int = 60, exposure_ms: float = 1.0, noise: float = 2.0) -> dict:
    """Centroid error of complete lumps; border flags of cut lumps."""
    from perception.render import Appearance
    look = Appearance(exposure_ms=exposure_ms, noise_sigma=noise)
    from perception.evaluate import match_lumps
    from perception.lumps import detect_lumps
    from perception.render import render_belt_frame
    errors, cut_as_complete, complete_as_border, false_pos, missed_complete = [], 0, 0, 0, 0
    n_cut = 0
    for seed in range(frames):
        frame = render_belt_frame(seed, LUMPS_PER_FRAME, appearance=look)
        matches, missed = match_lumps(frame, detect_lumps(frame.image))
        missed_complete += sum(1 for t in missed if not t.cut)
        for m in matches:
            if m.truth is None:
                false_pos += 1
            elif m.truth.cut:
                n_cut += 1
                cut_as_complete += int(not m.lump.border)
            else:
                errors.append(m.centroid_error_px)
                complete_as_border += int(m.lump.border)
    e = np.array(errors)
    return {"benchmark": "centroid", "frames": frames, "exposure_ms": exposure_ms,
            "motion_blur_px": round(frame.motion_blur_px, 2), "noise_sigma": noise,
            "complete_lumps": int(e.size),
            "error_px_mean": float(e.mean()), "error_px_median": float(np.median(e)),
            "error_px_p95": float(np.percentile(e, 95)), "error_px_max": float(e.max()),
            "goal_px": 0.3, "goal_met": bool(e.max() <= 0.3 and cut_as_complete == 0),
            "cut_lumps_detected": n_cut, "cut_reported_complete": cut_as_complete,
            "complete_flagged_border": complete_as_border, "false_positives": false_pos,
            "complete_lumps_missed": missed_complete}


BELT_SEED0 = 5000         # empty-belt frames the background model learns from
TOUCHING_FRACTION = 0.1


def belt_model(conditions: str, frames: int = 10):
    """A background model learned from ``frames`` empty-belt frames under ``conditions``."""
    from perception.background import BeltBackground
    from perception.render import conditions as named, render_empty_belt
    look = named(conditions)
    return BeltBackground.learn(render_empty_belt(BELT_SEED0 + i, appearance=look)
                                for i in range(frames))


class BeltScore:
    """Running tallies of :func:`bench_belt` for one set of conditions."""

    def __init__(self, table: bool = False):
        self.errors = {"plain": [], "veined": [], "touching": []}
        self.table = table               # keep the per-lump rows (off: frame times untouched)
        self.found = self.reportable = self.false = 0
        self.pairs = self.pairs_split = 0
        self.wall_ms, self.cpu_ms = [], []
        self.rows: list[dict] = []       # one per complete lump (:func:`lump_row`)

    def add(self, frame, lumps, min_area_px: float, seed: int = -1) -> None:
        from perception.evaluate import match_lumps
        matches, _ = match_lumps(frame, lumps)
        if self.table:
            self.rows += [lump_row(frame, m, seed) for m in matches
                          if m.truth is not None and not m.truth.cut]
        visible_area = np.bincount(frame.labels.ravel(), minlength=len(frame.lumps) + 1)[1:]
        hit = {m.truth.index for m in matches if m.truth is not None}
        self.false += sum(m.truth is None for m in matches)
        for t in frame.lumps:
            if t.visible and visible_area[t.index] >= min_area_px:
                self.reportable += 1
                self.found += t.index in hit
        for m in matches:
            if m.truth is not None and not m.truth.cut:
                kind = ("touching" if m.truth.touching is not None
                        else "veined" if m.truth.textured else "plain")
                self.errors[kind].append(m.centroid_error_px)
        for t in frame.lumps:
            if t.touching is not None and t.index < t.touching:
                self.pairs += 1
                self.pairs_split += t.index in hit and t.touching in hit

    def worst(self, k: int) -> list[dict]:
        """The ``k`` complete lumps with the largest centroid error, worst first."""
        return sorted(self.rows, key=lambda r: -r["error_px"])[:k]

    def summary(self) -> dict:
        out = {}
        every = [e for v in self.errors.values() for e in v]
        for kind, errs in [("complete", every), *self.errors.items()]:
            e = np.asarray(errs)
            out[f"{kind}_n"] = int(e.size)
            if e.size:
                out[f"{kind}_p95_px"] = float(np.percentile(e, 95))
                out[f"{kind}_max_px"] = float(e.max())
        out.update(found=self.found, reportable=self.reportable,
                   found_fraction=self.found / max(self.reportable, 1),
                   false_lumps=self.false, touching_pairs=self.pairs,
                   pairs_split=self.pairs_split,
                   split_fraction=self.pairs_split / max(self.pairs, 1),
                   median_ms=float(np.median(self.wall_ms)),
                   p90_ms=float(np.percentile(self.wall_ms, 90)),
                   cpu_median_ms=float(np.median(self.cpu_ms)),
                   cpu_p90_ms=float(np.percentile(self.cpu_ms, 90)))
        return out


def lump_row(frame, match, seed: int) -> dict:
    """One complete lump of the per-lump error table: seed, lump index, kind (``touching``
    / ``veined`` / ``plain``; ``veined`` also flags a veined lump of a pair), class, the error
    vector (detected − true centroid, px) and what the detected mask (the filled outer outline
    of the detection) got wrong against the truth mask (the renderer's labels): pixels
    ``missed`` (``missed_deep``: more than 2.5 px inside the true outline), ``extra``
    (``extra_far``: more than 2.5 px outside it; ``extra_other``: on another lump), and the
    centroid shift (px) each alone causes; ``shift_weights``: the reported centroid less that
    of the detected mask (the edge pixels' membership weights, :mod:`perception.lumps.membership`)."""
    import cv2
    t, lump = match.truth, match.lump
    x, y, w, h = lump.bbox
    H, W = frame.image.shape
    x0, y0, x1, y1 = max(0, x - 4), max(0, y - 4), min(W, x + w + 4), min(H, y + h + 4)
    det = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.drawContours(det, [(lump.contour - [x0, y0]).reshape(-1, 1, 2).astype(np.int32)], 0, 1,
                     thickness=-1)
    labels = frame.labels[y0:y1, x0:x1]
    true = (labels == t.index + 1).astype(np.uint8)
    missed, extra = (true == 1) & (det == 0), (true == 0) & (det == 1)
    inside = cv2.distanceTransform(true, cv2.DIST_L2, 3)
    outside = cv2.distanceTransform(1 - true, cv2.DIST_L2, 3)
    vv, uu = np.mgrid[y0:y1, x0:x1]
    area, (cu, cv) = float(true.sum()), t.centroid_px

    def shift(sel, sign):
        return [round(sign * float((uu[sel] - cu).sum()) / area, 3),
                round(sign * float((vv[sel] - cv).sum()) / area, 3)]
    kind = "touching" if t.touching is not None else "veined" if t.textured else "plain"
    return {"seed": seed, "lump": t.index, "kind": kind, "veined": bool(t.textured),
            "class": t.cls, "error_px": round(match.centroid_error_px, 3),
            "error_uv": [round(lump.u - cu, 3), round(lump.v - cv, 3)],
            "missed": int(missed.sum()), "missed_deep": int((inside[missed] > 2.5).sum()),
            "extra": int(extra.sum()), "extra_far": int((outside[extra] > 2.5).sum()),
            "extra_other": int((extra & (labels > 0)).sum()),
            "shift_missed": shift(missed, -1.0), "shift_extra": shift(extra, 1.0),
            "shift_weights": [round(lump.u - float(uu[det == 1].mean()), 3),
                              round(lump.v - float(vv[det == 1].mean()), 3)]}


def bench_belt(frames: int = 40, conditions=("default", "uneven", "dark"),
               touching: float = TOUCHING_FRACTION, background: str = "learned",
               seed0: int = 0, worst: int = 0) -> dict:
    """The real-belt goals on rendered frames (seeds ``seed0`` … ``seed0 + frames − 1``)
    under each set of ``conditions``: centroid
    errors of complete lumps (plain, veined, touching), lumps found (of those with at least
    ``min_area_px`` in view), false lumps, touching pairs split, time per frame (detection +
    background update, one thread). ``background``: "learned" (10 empty-belt frames, then
    updated by every frame) or "frame" (estimated from each frame alone). ``worst`` > 0: also
    the per-lump error table (:func:`lump_row`) of that many worst lumps per condition."""
    from perception.lumps import DetectorSettings, detect_lumps
    from perception.render import conditions as named, render_belt_frame
    note = single_core()
    settings = DetectorSettings()
    out = {"benchmark": "belt", "frames_per_condition": frames, "first_seed": seed0,
           "touching_fraction": touching, "background": background, "threads": note}
    for name in tqdm(conditions, desc="conditions"):
        look = named(name)
        model = belt_model(name) if background == "learned" else None
        score = BeltScore(table=worst > 0)
        for seed in range(seed0, seed0 + frames):
            frame = render_belt_frame(seed, LUMPS_PER_FRAME, appearance=look,
                                      touching_fraction=touching)
            c0, t0 = time.process_time(), time.perf_counter()
            lumps = detect_lumps(frame.image, settings, background=model)
            score.wall_ms.append((time.perf_counter() - t0) * 1e3)
            score.cpu_ms.append((time.process_time() - c0) * 1e3)
            score.add(frame, lumps, settings.min_area_px, seed)
        out[name] = score.summary()
        if worst:
            out[f"{name}_worst"] = score.worst(worst)
    return out


CLASSIFIER_CONDITIONS = ("default", "uneven", "dark")


def bench_classifier(frames: int = 30, folds: int = 5) -> dict:
    """The classifier goals on rendered frames of every named condition (10 % touching):
    k-fold accuracy of a model trained on detected lumps (whole frames held out); the shipped
    model on the same frames (it was trained on seeds 1000…); and the share of belt regions
    (:func:`perception.evaluate.background_features`) the shipped model calls ``unknown``."""
    from perception.classify import UNKNOWN, default_classifier
    from perception.evaluate import background_features, labelled_features
    from perception.training import Labelled, confusion_report, cross_validate
    X, y, border, frame = labelled_features(range(frames), LUMPS_PER_FRAME,
                                            conditions=CLASSIFIER_CONDITIONS,
                                            touching=TOUCHING_FRACTION)
    data = Labelled(X, y, frame, [str(i) for i in range(int(frame.max()) + 1)])
    out = {"benchmark": "classifier", "frames": frames * len(CLASSIFIER_CONDITIONS),
           "conditions": list(CLASSIFIER_CONDITIONS), "lumps": len(y),
           "kfold": cross_validate(data, folds)}
    clf = default_classifier()
    labels, _ = clf.classify(X)
    out["shipped_model"] = confusion_report(y, labels, list(clf.classes))
    out["shipped_model_complete"] = confusion_report(
        [v for v, b in zip(y, border, strict=True) if not b],
        [v for v, b in zip(labels, border, strict=True) if not b], list(clf.classes))
    B = background_features(range(frames), CLASSIFIER_CONDITIONS)
    belt_labels, _ = clf.classify(B)
    out["belt_regions"] = len(B)
    out["belt_regions_unknown"] = float(np.mean(np.array(belt_labels) == UNKNOWN))
    out["goal_accuracy"], out["goal_unknown"] = 0.90, 0.95
    return out


def train_classifier(frames: int = 60, path=None) -> dict:
    """Fit the shipped model on detected lumps of seeds 1000… under every named condition, as
    rendered and after JPEG at :data:`AUGMENT_QUALITIES` (for MJPG cameras and recordings)."""
    from perception.classify import DEFAULT_MODEL_PATH, GaussianClassifier
    from perception.evaluate_colour import scene_features, to_labelled
    seeds = range(TRAIN_SEED0, TRAIN_SEED0 + frames)
    sets = scene_features(CLASSIFIER_CONDITIONS, seeds, LUMPS_PER_FRAME, TOUCHING_FRACTION,
                          (None, *AUGMENT_QUALITIES))
    data = to_labelled(list(sets.values()), colour=False)
    clf = GaussianClassifier.fit(data.features, data.labels, groups=data.image_index)
    clf.training = {"source": "rendered frames (python -m studies.bench.perception "
                              "train-classifier)",
                    "conditions": list(CLASSIFIER_CONDITIONS), "lumps": len(sets[None].labels),
                    "augment_jpeg": list(AUGMENT_QUALITIES),
                    "seeds": [TRAIN_SEED0, TRAIN_SEED0 + frames - 1]}
    target = path or DEFAULT_MODEL_PATH
    clf.save(target)
    return {"benchmark": "train-classifier", "frames": frames, "lumps": len(sets[None].labels),
            "with_jpeg_copies": len(data.labels),
            "seeds": [TRAIN_SEED0, TRAIN_SEED0 + frames - 1], "written": str(target)}

# ---------------------------------------------------------------------------- colour, JPEG

JPEG_QUALITY = 75             # the compressed frames scored (a typical MJPG setting)
AUGMENT_QUALITIES = (50, 90)  # training copies of the "after" models (not the scored quality)


def _score(train, test, belt, colour: bool, folds: int) -> dict:
    """k-fold (whole frames held out) of models fitted on ``train``'s folds, scored on
    ``test``'s held-out frames; belt regions called unknown by a model fitted on all of
    ``train``."""
    from perception.classify import UNKNOWN, GaussianClassifier
    from perception.evaluate_colour import to_labelled
    data, held_out = to_labelled(train, colour), to_labelled([test], colour)
    report = cross_validate_report(data, held_out, folds)
    model = GaussianClassifier.fit(data.features, data.labels, groups=data.image_index)
    labels, _ = model.classify(belt.features(colour))
    report["belt_regions"] = len(labels)
    report["belt_unknown"] = float(np.mean(np.array(labels) == UNKNOWN))
    return report


def cross_validate_report(data, test, folds: int) -> dict:
    from perception.training import cross_validate
    r = cross_validate(data, folds, test=test)
    return {"n": r["n"], "accuracy": r["accuracy"], "unknown_fraction": r["unknown_fraction"],
            "per_class": {c: {"precision": v["precision"], "recall": v["recall"]}
                          for c, v in r["per_class"].items()},
            "confusion": r["confusion"]["matrix"]}


def bench_colour(frames: int = 30, folds: int = 5, quality: int = JPEG_QUALITY) -> dict:
    """Classifier on (a) grey frames of the three grey conditions, (b) colour frames
    (``colour`` scene), (c) the ``overlap`` scene (coal and gangue of the same grey) with grey
    features only and with colour features, (d) the grey and colour frames after JPEG at
    ``quality``: models trained on uncompressed frames ("before") and on uncompressed plus
    JPEG copies at :data:`AUGMENT_QUALITIES` ("after"). Belt regions → unknown for each."""
    from perception.evaluate_colour import belt_regions, scene_features
    from perception.render import COLOUR_SCENES
    qualities = (None, quality, *AUGMENT_QUALITIES)
    out = {"benchmark": "colour", "frames_per_scene": frames, "folds": folds,
           "jpeg_quality": quality, "augment_qualities": list(AUGMENT_QUALITIES)}
    groups = {"grey": CLASSIFIER_CONDITIONS, **{c: (c,) for c in COLOUR_SCENES}}
    for name, scenes in tqdm(groups.items(), desc="scenes", unit="group"):
        lumps = scene_features(scenes, range(frames), LUMPS_PER_FRAME, TOUCHING_FRACTION,
                               qualities)
        belt = belt_regions(scenes, range(frames), qualities=(None, quality))
        kinds = (False,) if name == "grey" else (False, True)
        for colour in kinds:
            key = f"{name}/{'colour' if colour else 'grey'}-features"
            out[key] = _score([lumps[None]], lumps[None], belt[None], colour, folds)
            if name == "overlap":
                continue
            augmented = [lumps[None]] + [lumps[q] for q in AUGMENT_QUALITIES]
            out[f"{key}/jpeg{quality}-before"] = _score([lumps[None]], lumps[quality],
                                                        belt[quality], colour, folds)
            out[f"{key}/jpeg{quality}-after"] = _score(augmented, lumps[quality],
                                                       belt[quality], colour, folds)
            out[f"{key}/clean-after"] = _score(augmented, lumps[None], belt[None], colour,
                                               folds)
        if name == "grey":
            out.update(_shipped(lumps[None], lumps[quality], belt, quality))
    return out


def _shipped(clean, compressed, belt, quality: int) -> dict:
    """The shipped model (trained on seeds 1000…) on these frames, uncompressed and JPEG."""
    from perception.classify import UNKNOWN, default_classifier
    from perception.training import confusion_report
    clf = default_classifier()
    out = {}
    for tag, lumps, regions in (("", clean, belt[None]),
                                (f"/jpeg{quality}", compressed, belt[quality])):
        r = confusion_report(lumps.labels, clf.classify(lumps.grey)[0], list(clf.classes))
        r["per_class"] = {c: {"precision": v["precision"], "recall": v["recall"]}
                          for c, v in r["per_class"].items()}
        r["belt_regions"] = len(regions.labels)
        r["belt_unknown"] = float(np.mean(np.array(clf.classify(regions.grey)[0]) == UNKNOWN))
        out[f"grey/shipped-model{tag}"] = r
    return out


def _print_colour(result: dict) -> None:
    print(f"== colour ({result['frames_per_scene']} frames per scene, {result['folds']}-fold "
          "by frame)")
    print(f"   {'case':<48} {'n':>5} {'acc':>6} {'unk':>6} {'coal P/R':>12} "
          f"{'gangue P/R':>12} {'belt→unk':>9}")
    for key, r in result.items():
        if not isinstance(r, dict):
            continue
        pr = ["/".join("–" if v is None else f"{v:.3f}" for v in (p["precision"], p["recall"]))
              for p in r["per_class"].values()]
        print(f"   {key:<48} {r['n']:>5} {r['accuracy']:>6.3f} {r['unknown_fraction']:>6.3f} "
              f"{pr[0]:>12} {pr[1]:>12} {r['belt_unknown']:>9.3f}")


def charuco_run(n_views: int, seed: int, camera=None, px_per_mm: float = 8.0, fix_k3=True):
    """Render ``n_views`` ChArUco views, detect, calibrate; returns (result, truth camera)."""
    from perception.camera import demo_camera
    from perception.charuco import BoardSpec, calibrate_intrinsics, detect_charuco, make_detector
    from perception.render import random_board_poses, render_charuco_view
    board = BoardSpec()
    camera = camera or demo_camera()
    detector = make_detector(board)
    poses = random_board_poses(n_views, board, camera, seed=seed)
    detections = [detect_charuco(render_charuco_view(board, camera, r, t, seed=seed * 100 + i,
                                                     px_per_mm=px_per_mm)[0], board, detector)
                  for i, (r, t) in enumerate(poses)]
    return calibrate_intrinsics(detections, board, camera.image_size, fix_k3=fix_k3), camera


def bench_charuco(views: int = 15, runs: int = 5, fix_k3: bool = True) -> dict:
    """Focal-length recovery from ``views`` rendered views, repeated over ``runs`` pose sets."""
    rows = []
    for run in range(runs):
        res, cam = charuco_run(views, seed=run, fix_k3=fix_k3)
        K, K0 = res.camera.K, cam.K
        rows.append({"run": run, "views_used": res.n_views, "corners": res.n_corners,
                     "rms_px": res.rms_px,
                     "fx_error_pct": 100 * (K[0, 0] / K0[0, 0] - 1),
                     "fy_error_pct": 100 * (K[1, 1] / K0[1, 1] - 1),
                     "cx_error_px": K[0, 2] - K0[0, 2], "cy_error_px": K[1, 2] - K0[1, 2],
                     "k1_error": res.camera.dist[0] - cam.dist[0],
                     "fx_std_pct": 100 * res.std["fx"] / K0[0, 0]})
    worst = max(max(abs(r["fx_error_pct"]), abs(r["fy_error_pct"])) for r in rows)
    return {"benchmark": "charuco", "views": views, "k3": "fixed at 0" if fix_k3 else "free",
            "runs": rows,
            "worst_focal_error_pct": worst, "goal_pct": 0.2, "goal_met": bool(worst <= 0.2),
            "camera": "docs/spec.md §7 camera with distortion " + str([float(d) for d in cam.dist])}


def _print(result: dict) -> None:
    name = result["benchmark"]
    print(f"== {name}")
    for k, v in result.items():
        if k == "runs" or k.endswith("_worst"):
            for r in v:
                head = "" if k == "runs" else k[:-len("_worst")] + ": "
                print("   " + head + ", ".join(f"{a}={b:.4g}" if isinstance(b, float)
                                               else f"{a}={b}" for a, b in r.items()))
        elif isinstance(v, dict):
            print(f"   {k}: " + ", ".join(f"{a}={b:.4g}" if isinstance(b, float) else f"{a}={b}"
                                         for a, b in v.items()))
        elif k != "benchmark":
            print(f"   {k}: {v:.4g}" if isinstance(v, float) else f"   {k}: {v}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m studies.bench.perception", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("which", choices=["all", "belt", "fps", "centroid", "classifier", "charuco",
                                     "train-classifier", "colour"])
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--views", type=int, default=15)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--lumps", type=int, default=LUMPS_PER_FRAME, help="fps: lumps per frame")
    p.add_argument("--exposure-ms", type=float, default=1.0, help="centroid: exposure")
    p.add_argument("--noise", type=float, default=2.0, help="centroid: sensor noise σ")
    p.add_argument("--free-k3", action="store_true", help="charuco: also estimate k3")
    p.add_argument("--touching", type=float, default=TOUCHING_FRACTION,
                   help="belt: share of lumps placed touching another")
    p.add_argument("--background", choices=["learned", "frame"], default="learned",
                   help="belt: background model learned from belt frames, or per frame")
    p.add_argument("--seed0", type=int, default=0,
                   help="belt: first frame seed (other seeds than the benchmark's 0…: a check "
                        "against tuning to them)")
    p.add_argument("--worst", type=int, default=0,
                   help="belt: also print the per-lump error table of the N worst lumps per "
                        "condition (error vector, pixels the mask missed or added vs the truth)")
    p.add_argument("--conditions", default="default,uneven,dark",
                   help="belt: comma-separated named conditions (perception.render.conditions)")
    p.add_argument("--quality", type=int, default=JPEG_QUALITY,
                   help="colour: JPEG quality of the compressed frames scored")
    p.add_argument("--json", action="store_true", help="print one JSON object per benchmark")
    a = p.parse_args(argv)
    jobs = {"belt": lambda: bench_belt(a.frames or 40, tuple(a.conditions.split(",")),
                                       a.touching, a.background, a.seed0, a.worst),
            "fps": lambda: bench_fps(a.frames or 20, a.repeats, a.lumps),
            "centroid": lambda: bench_centroid(a.frames or 60, a.exposure_ms, a.noise),
            "classifier": lambda: bench_classifier(a.frames or 30),
            "charuco": lambda: bench_charuco(a.views, a.runs, not a.free_k3),
            "train-classifier": lambda: train_classifier(a.frames or 60),
            "colour": lambda: bench_colour(a.frames or 30, quality=a.quality)}
    order = (["belt", "centroid", "classifier", "charuco", "fps"] if a.which == "all"
             else [a.which])
    for name in order:
        t0 = time.perf_counter()
        result = jobs[name]()
        result["wall_s"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(result)) if a.json else (_print_colour if name == "colour"
                                                   else _print)(result)
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
