"""``sortcal train-classifier --images DIR --masks DIR --classes CLASSES.json -o MODEL.json``.

Trains the lump classifier (:class:`perception.classify.GaussianClassifier`) on labelled
images (:mod:`perception.training`): masks are PNGs named like their images, CLASSES.json maps
a class name to its mask colour as RGB (``{"coal": [128, 0, 0], "gangue": [0, 128, 0]}``), each
connected region of a class colour is one lump. Colour images give colour features too
(``--features auto``, the default: colour when every image is colour; ``grey`` or ``colour``
to choose); the model records which, and ``sortcal detect`` then needs images of the same kind.
``--augment-jpeg Q`` also trains on every image JPEG-compressed at quality Q (for MJPG cameras
and compressed recordings). Prints a k-fold report (whole images held
out): accuracy, per-class precision/recall, confusion matrix, the share of held-out lumps the
out-of-distribution test called ``unknown``; then fits on everything and writes MODEL.json
(with the report in its ``training`` block) for ``sortcal detect --classifier MODEL.json``.
"""
from __future__ import annotations

import argparse

from calib.errors import InputError
from calib.option_range import declare_ranges


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "train-classifier", help="train the lump classifier on labelled images (masks)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", required=True, metavar="DIR", help="belt images")
    p.add_argument("--masks", required=True, metavar="DIR",
                   help="label masks: <image name>.png, same size, lumps painted in class colours")
    p.add_argument("--classes", required=True, metavar="CLASSES.json",
                   help='class name → mask colour RGB, e.g. {"coal": [128, 0, 0], ...}')
    p.add_argument("-o", "--output", required=True, metavar="MODEL.json")
    p.add_argument("--folds", type=int, default=5, help="k of the k-fold report (default 5)")
    p.add_argument("--min-region-px", type=int, default=64, metavar="PX",
                   help="ignore painted regions smaller than this (default 64 px²)")
    p.add_argument("--ood-quantile", type=float, default=0.995,
                   help="share of each class's training lumps inside its typical range; "
                        "regions outside it for every class are 'unknown' (default 0.995)")
    p.add_argument("--features", choices=["auto", "grey", "colour"], default="auto",
                   help="grey-level and texture features, plus colour features for colour "
                        "images (auto: colour if every image is colour)")
    p.add_argument("--augment-jpeg", type=int, action="append", default=[], metavar="Q",
                   help="also train on each image JPEG-compressed at quality Q (1–100; "
                        "repeat for more qualities)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    declare_ranges(p, SETTING_RANGES)
    p.set_defaults(func=run)


# both ends included; the k-fold report's k is checked against the images too
SETTING_RANGES = {"folds": (2, 1000), "min_region_px": (1, 100_000_000),
                  "ood_quantile": (0.6, 0.9999), "augment_jpeg": (1, 100)}


def format_report(report: dict) -> str:
    lines = [f"k-fold ({report['folds']} folds, whole images held out): {report['n']} lumps, "
             f"accuracy {report['accuracy']:.3f}, unknown {report['unknown_fraction']:.3f}"]
    lines.append(f"  {'class':>10} {'n':>6} {'precision':>9} {'recall':>7}")
    for c, r in report["per_class"].items():
        p = "–" if r["precision"] is None else f"{r['precision']:.3f}"
        q = "–" if r["recall"] is None else f"{r['recall']:.3f}"
        lines.append(f"  {c:>10} {r['n']:>6} {p:>9} {q:>7}")
    conf = report["confusion"]
    lines.append("  confusion (rows true, columns predicted): " + " ".join(conf["columns"]))
    for name, row in zip(conf["rows"], conf["matrix"], strict=True):
        lines.append(f"  {name:>10} " + " ".join(f"{v:>7}" for v in row))
    return "\n".join(lines)


def run(args) -> int:
    import json
    import os
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import numpy as np

    from perception.classify import GaussianClassifier
    from perception.training import cross_validate, load_labelled, read_classes
    classes = read_classes(args.classes)
    data = load_labelled(args.images, args.masks, classes, min_region_px=args.min_region_px,
                         progress=not args.json, features=args.features,
                         augment_jpeg=tuple(args.augment_jpeg))
    missing = [c for c in classes if c not in data.labels]
    if missing:
        raise InputError(f"no labelled region of class {', '.join(missing)} in the masks "
                         f"(--min-region-px {args.min_region_px}: smaller ones are left out)",
                         source=args.masks)
    fit_kw = {"ood_quantile": args.ood_quantile}
    try:
        report = cross_validate(data, args.folds, **fit_kw)
        model = GaussianClassifier.fit(data.features, data.labels, **fit_kw,
                                       feature_names=data.feature_names,
                                       groups=data.image_index)
    except ValueError as exc:
        raise InputError(str(exc), source=args.images) from exc
    model.training = {"images": len(data.images), "lumps": int(np.sum(~data.augmented)),
                      "colours": {c: list(v) for c, v in classes.items()},
                      "features": "colour" if model.uses_colour else "grey",
                      "augment_jpeg": list(args.augment_jpeg), "kfold": report}
    model.save(args.output)
    print(json.dumps(report) if args.json else format_report(report), flush=True)
    return 0
