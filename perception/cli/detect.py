"""``sortcal detect IMAGE... [--json]``: lumps in belt images; ``sortcal train-classifier``.

One JSON object per image (one per line with ``--json``)::

    {"image": PATH, "ms": 12.3,
     "detections": [{"u", "v", "area_px", "radius_px", "extent_px", "border", "class", "score"}, ...],
     "motion_blur_px_estimated": 1.9, "centroid_trusted": true}

``u, v`` are the sub-pixel centroid in pixels (centre of the top-left pixel at (0, 0)),
``area_px`` px², ``radius_px`` the equivalent radius sqrt(area/π), ``extent_px`` the largest
centroid-to-outline distance (what `sortcal replay` expects in its STREAM ``radius_px`` column,
so that its edge sieve sees the whole lump), ``border`` true when the
image edge cuts the lump (its centroid is then that of the visible part), ``class`` a class
of the classifier ("coal", "gangue" for the built-in one) or "unknown" when the lump looks like
nothing the classifier was trained on, ``score`` the posterior probability of that class (for
"unknown": the share of the nearest class's training lumps that were even less typical).
``ms`` is the time to detect, classify and estimate the blur, without reading the file.

Every object also has ``"motion_blur_px_estimated"``: the belt's travel during the exposure
(px along u) as the image shows it — the lumps' edges across u widened beyond those across v
(:mod:`perception.blur`), null when too few clean edges were seen (fewer than 12 each way) —
and ``"centroid_trusted"``: false above 12 px of blur, where the half-height cut of an outline
smeared that far is no longer the outline (centroid p95 0.294 px at 12 px of blur, 0.42 at
13.5 px, 2.05 px at 37 px); the results are then written and the command exits 3, naming the
images. With ``--motion-blur-px PX`` (belt speed × exposure × px per mm) the told blur stands
(the object also has ``"motion_blur_px"``), with a warning when the estimate differs from it by
more than 5 px and a third. A blur common to every edge (defocus) is not motion blur; above a
Gaussian σ of 2.5 px it is warned about.

Colour images: lumps are detected on their grey (BT.601 luma); a classifier trained on colour
images (``sortcal train-classifier`` with colour images) adds colour features from the colour
image, and refuses grey images (exit 2, naming the image and the model). A grey classifier
(such as the built-in one) uses the grey of colour images and ignores their colour.

With ``--belt-image`` the belt's background (light, vignetting, the belt's own spread) is
learned from those frames of the empty or moving belt first, then updated slowly from every
image detected; without it, each image's belt is estimated from that image alone.
"""
from __future__ import annotations

import argparse

from calib.errors import InputError
from calib.option_range import declare_ranges

# Motion blur (px along the belt) up to which the centroid goal (p95 ≤ 0.3 px) holds: the
# half-height cut of an outline smeared this far is no longer the outline (round 10, blur13,
# complete lumps of 18 frames, touching pairs included: p95 0.23 px at 10 px, 0.294 at 12,
# 0.42 at 13.5, 0.53 at 16.2, 2.05 at 37; docs/bench-perception.md).
MAX_MOTION_BLUR_PX = 12.0
# A told blur and the images' estimate this far apart (and a third of the told figure) are
# warned about; so are edges blurred in every direction beyond this σ (defocus; the demo
# optics measure ≈ 1.0 px; rendered σ 3.2 px: centroid p95 0.39 / 0.56 / 0.60 px default /
# uneven / dark, round 11, blur14, studies.bench.blur_estimate).
TOLD_DIFFERS_PX = 5.0
DEFOCUS_SIGMA_PX = 2.5
MAX_LUMP_SHARE = 0.5    # of the frame: more is the belt taken for material (--belt-level 0: the
                        # whole 2592×2048 frame was one "lump", exit 0)
# what a blur above MAX_MOTION_BLUR_PX does, told or measured (blur13's figure)
BLURRED_CENTROIDS = ("the centroids may be off by more than 0.3 px (2.05 px p95 at 37 px; "
                     "centroid_trusted false, exit 3)")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "detect", help="detect and classify coal/gangue lumps in belt images",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", metavar="IMAGE",
                   help="8-bit belt images (PNG, TIFF, JPEG, ...), grey or colour")
    p.add_argument("--json", action="store_true", help="print one JSON object per image")
    p.add_argument("-o", "--output", metavar="FILE",
                   help="also write the JSON lines to FILE (written atomically)")
    p.add_argument("--classifier", metavar="MODEL.json|module:attr",
                   help="classifier to use instead of the built-in model")
    p.add_argument("--no-classify", action="store_true", help="skip classification")
    p.add_argument("--belt-image", action="append", default=[], metavar="FILE",
                   help="a frame of the empty or moving belt to learn the background from "
                        "(repeat the option for more frames)")
    p.add_argument("--contrast", type=float, default=None,
                   help="difference from the belt's grey, as a fraction of it, that counts as "
                        "material (default 0.12)")
    p.add_argument("--min-area", type=float, default=None, metavar="PX",
                   help="smallest region reported, px² (default 8000)")
    p.add_argument("--belt-level", type=float, default=None, metavar="GREY",
                   help="belt grey level (default: estimated per image)")
    p.add_argument("--motion-blur-px", type=float, default=None, metavar="PX",
                   help="belt travel during the exposure in the image, px (belt speed × "
                        f"exposure × px per mm); above {MAX_MOTION_BLUR_PX:g} px the centroids "
                        "are written but flagged (exit 3)")
    declare_ranges(p, SETTING_RANGES)
    p.set_defaults(func=run)


# the detector's settings, both ends included: a contrast of 1e-300 calls the belt's own
# texture material, a 1e300 px² region or blur no image has (1e7 px²: a 10-megapixel frame)
SETTING_RANGES = {"contrast": (0.01, 0.99), "min_area": (1.0, 1e7), "belt_level": (0.0, 255.0),
                  "motion_blur_px": (0.0, 10_000.0)}


def _settings(args):
    from perception.lumps import DetectorSettings
    s = DetectorSettings()
    if args.contrast is not None:
        s.contrast = args.contrast
    if args.min_area is not None:
        s.min_area_px = args.min_area
    if args.belt_level is not None:
        s.belt_level = args.belt_level
    return s


def _classifier(args):
    from perception.classify import default_classifier, load_classifier
    if args.no_classify:
        if args.classifier:
            raise InputError("with --no-classify nothing is classified: give one or the other",
                             field="--classifier")
        return None
    if args.classifier:
        try:
            return load_classifier(args.classifier)
        except ValueError as exc:
            raise InputError(str(exc), source=args.classifier, field="--classifier") from exc
    return default_classifier()


def _grid(shape, settings) -> tuple[int, int]:
    return (max(1, shape[0] // settings.scale), max(1, shape[1] // settings.scale))


def _background(args, settings, shape):
    """The belt model learned from ``--belt-image`` frames (all of the images' size), or None."""
    if not args.belt_image:
        return None
    from perception.background import BeltBackground
    frames = []
    for path in args.belt_image:
        img = read_grey(path)
        _check_size(img, path, settings)
        if img.shape != shape:
            raise InputError(f"belt image is {img.shape[1]}×{img.shape[0]} px, the images "
                             f"{shape[1]}×{shape[0]} px", source=path)
        frames.append(img)
    return BeltBackground.learn(frames, settings.scale, settings.contrast, settings.k_sigma)


def _check_size(img, path: str, settings) -> None:
    """The belt model needs 2 × 2 cells of ``settings.scale`` px: refuse smaller images."""
    from perception.background import least_frame_side
    least = least_frame_side(settings.scale)
    if min(img.shape[:2]) < least:
        raise InputError(f"image is {img.shape[1]}×{img.shape[0]} px: too small for the "
                         f"detector (at least {least} px each way)", source=path)


def read_grey(path: str):
    """Read an image file as greyscale uint8 (H, W); InputError if unreadable."""
    return read_image(path)[1]


def read_image(path: str):
    """(colour, grey): the image file as BGR uint8 (H, W, 3) — None for a grey image or one
    whose three channels are equal — and its grey (H, W) uint8; InputError if unreadable."""
    import cv2
    import numpy as np
    from pathlib import Path

    from perception.colour import is_colour
    if Path(path).is_dir():
        raise InputError("is a directory, expected an image file (give the files: DIR/*.png)",
                         source=path)
    if not Path(path).is_file():
        raise InputError("no such image file", source=path)
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("cannot read as an image", source=path)
    colour = None
    if img.ndim == 3 and img.dtype == np.uint8 and img.shape[2] in (3, 4):
        bgr = img[..., :3] if img.shape[2] == 4 else img
        colour = np.ascontiguousarray(bgr) if is_colour(bgr) else None
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise InputError(f"expected 8-bit greyscale pixels, got {img.dtype} {img.shape}",
                         source=path)
    return colour, img


def _check_kind(classifier, images, model: str | None) -> None:
    """A colour model needs colour images: InputError naming the first grey one."""
    from perception.classify import uses_colour
    if classifier is None or not uses_colour(classifier):
        return
    for path, (colour, _) in images:
        if colour is None:
            raise InputError(f"grey image, but the classifier {model or 'model'} uses colour "
                             "features (trained on colour images): give colour images or a "
                             "classifier trained on grey ones", source=path)


def format_table(record: dict) -> str:
    lines = [f"{record['image']}: {len(record['detections'])} lumps, {record['ms']:.1f} ms"]
    if record["detections"]:
        lines.append(f"  {'u':>9} {'v':>9} {'area_px':>9} {'r_px':>7} {'border':>6} "
                     f"{'class':>7} {'score':>6}")
        for d in record["detections"]:
            score = "" if d["score"] is None else f"{d['score']:.3f}"
            lines.append(f"  {d['u']:9.2f} {d['v']:9.2f} {d['area_px']:9.0f} "
                         f"{d['radius_px']:7.1f} {'yes' if d['border'] else 'no':>6} "
                         f"{d['class']:>7} {score:>6}")
    return "\n".join(lines)


def run(args) -> int:
    import json
    import os
    import sys
    import time
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from perception.blur import estimate_motion_blur
    from perception.classify import classify_lumps
    from perception.lumps import detect_lumps
    settings = _settings(args)
    classifier = _classifier(args)
    images = [(path, read_image(path)) for path in args.images]   # fail before any output
    for path, (_, grey) in images:
        _check_size(grey, path, settings)
    _check_kind(classifier, images, args.classifier)
    background = _background(args, settings, images[0][1][1].shape)
    told = args.motion_blur_px
    blurred = told is not None and told > MAX_MOTION_BLUR_PX
    lines, blurs, no_belt = [], [], []
    for path, (colour, img) in images:
        if background is not None and background.mean.shape != _grid(img.shape, settings):
            raise InputError(f"image is {img.shape[1]}×{img.shape[0]} px, the belt images "
                             "another size", source=path)
        t0 = time.perf_counter()
        lumps = detect_lumps(img, settings, None, background=background)
        blur = estimate_motion_blur(img, [d.contour for d in lumps if not d.border])
        if classifier is not None:
            classify_lumps(img if colour is None else colour, lumps, classifier)
        ms = (time.perf_counter() - t0) * 1e3
        blurs.append((path, blur))
        estimated = None if blur.motion_px is None else round(blur.motion_px, 1)
        record = {"image": path, "ms": round(ms, 2), "detections": [d.as_dict() for d in lumps],
                  "motion_blur_px_estimated": estimated}
        if told is not None:
            record["motion_blur_px"] = told
        record["centroid_trusted"] = not (blurred or told is None and _too_blurred(estimated))
        lines.append(json.dumps(record))
        print(lines[-1] if args.json else format_table(record), flush=True)
        if any(d.area_px > MAX_LUMP_SHARE * img.size for d in lumps):
            no_belt.append(path)
    if args.output:
        from calib.atomic import write_text_atomic
        write_text_atomic(args.output, "\n".join(lines) + "\n")
    _warn_about_blur(blurs, told)
    if blurred:
        print(f"sortcal detect: written, but the motion blur ({told:g} px) is above "
              f"{MAX_MOTION_BLUR_PX:g} px: {BLURRED_CENTROIDS}", file=sys.stderr)
        return 3
    smeared = [(path, b.motion_px) for path, b in blurs if _too_blurred(b.motion_px)]
    if told is None and smeared:
        path, px = smeared[0]
        print(f"sortcal detect: written, but the lumps' edges show motion blur above "
              f"{MAX_MOTION_BLUR_PX:g} px along the belt in {len(smeared)} of {len(blurs)} "
              f"image(s) ({path}: {px:.1f} px, estimated from the image): {BLURRED_CENTROIDS}. "
              "Shorten the exposure, or give the blur if it is known: --motion-blur-px PX "
              "(belt speed × exposure × px per mm)", file=sys.stderr)
        return 3
    if no_belt:
        print(f"sortcal detect: written, but in {len(no_belt)} image(s) ({no_belt[0]}, ...) one "
              f"region covers more than {MAX_LUMP_SHARE:.0%} of the frame: the belt itself was "
              "taken for material (--belt-level or --contrast wrong for these images? a lump "
              "is a few % of the view) (exit 3)", file=sys.stderr)
        return 3
    return 0


def _too_blurred(estimated_px: float | None) -> bool:
    return estimated_px is not None and estimated_px > MAX_MOTION_BLUR_PX


def _warn_about_blur(blurs, told: float | None) -> None:
    """Warnings: a told blur the images' edges contradict (:data:`TOLD_DIFFERS_PX` and a
    third of it apart, in the median over the images), and edges blurred in every direction
    beyond :data:`DEFOCUS_SIGMA_PX` (out of focus: not motion blur) in images not flagged for
    motion blur (a long smear reaches the edges across v too)."""
    import logging

    import numpy as np
    log = logging.getLogger(__name__)
    seen = [b.motion_px for _, b in blurs if b.motion_px is not None]
    if told is not None and seen:
        median = float(np.median(seen))
        if abs(median - told) > max(TOLD_DIFFERS_PX, abs(told) / 3):
            log.warning("--motion-blur-px %g, but the lumps' edges show %.1f px of motion blur "
                        "(median of %d image(s)): the told figure is used; is it the belt's "
                        "travel during the exposure in this camera's pixels?", told, median,
                        len(seen))
    soft = [(path, b.sigma_px) for path, b in blurs if b.sigma_px is not None
            and b.sigma_px > DEFOCUS_SIGMA_PX and not _too_blurred(b.motion_px)]
    if soft:
        path, sigma = soft[0]
        log.warning("the lumps' edges are blurred in every direction in %d of %d image(s) "
                    "(%s: Gaussian σ %.1f px, above %g px): out of focus? Not motion blur, "
                    "but the centroids may miss 0.3 px (p95 0.39–0.60 px at σ 3.2 px on "
                    "rendered belts)", len(soft), len(blurs), path, sigma, DEFOCUS_SIGMA_PX)

