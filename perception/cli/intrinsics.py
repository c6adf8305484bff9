"""``sortcal intrinsics IMAGE... --board KIND --squares C R --square-mm S -o CAMERA.json``.

Camera intrinsics from board images: detection, candidate distortion models chosen by
leave-one-view-out error, jackknife-scaled covariance, trust checks, coverage plot
(CAMERA.coverage.png next to the output). The output file is a session fragment
``{"camera": {...}}`` (docs/spec.md §13). Exit status: 0 usable; 2 unusable input (unreadable
image, board not found in enough views); 3 written but not to be trusted (the reasons are
printed and stored under ``camera.warnings``).
"""
from __future__ import annotations

import argparse
import logging

from calib.errors import InputError

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    from perception import BOARD_KINDS
    p = subparsers.add_parser(
        "intrinsics", help="camera intrinsics from calibration-board images",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--board", choices=BOARD_KINDS, required=True)
    p.add_argument("--squares", nargs=2, type=int, required=True, metavar=("C", "R"),
                   help="squares (charuco, chessboard) or circles (circles, acircles) per row, rows")
    p.add_argument("--square-mm", type=float, required=True, metavar="S",
                   help="square side or circle spacing, mm")
    p.add_argument("--marker-mm", type=float, metavar="M", help="ChArUco marker side, mm")
    p.add_argument("--dictionary", default="DICT_6X6_250", help="ChArUco dictionary name")
    p.add_argument("--legacy-pattern", action="store_true",
                   help="ChArUco board from OpenCV < 4.6 or calib.io with an even number of rows")
    p.add_argument("--dot-mm", type=float, metavar="D",
                   help="circle grids: dot diameter, mm; the dot centroids are then corrected to "
                        "the images of the dot centres (perspective)")
    p.add_argument("--model", choices=("k1k2", "k3", "rational", "prism"),
                   help="force a distortion model (default: chosen by leave-one-view-out error)")
    p.add_argument("-o", "--output", required=True, metavar="CAMERA.json")
    p.add_argument("--json", action="store_true", help="print the camera block as JSON")
    p.set_defaults(func=run)


def _board(args):
    import cv2
    from perception.boards import Board
    if args.board == "charuco" and not hasattr(cv2.aruco, str(args.dictionary)):
        raise InputError(f"unknown ArUco dictionary {args.dictionary!r}", field="--dictionary")
    try:
        return Board(args.board, tuple(args.squares), args.square_mm, args.marker_mm,
                     args.dictionary, args.legacy_pattern)
    except ValueError as exc:
        raise InputError(str(exc), field="--board") from None


def summary(block: dict) -> str:
    K = block["K"]
    std = block["std"]
    lines = [f"model {block['model']} ({block['selection']['reason']})",
             f"fx {K[0][0]:.2f} ± {std['fx']:.2f}  fy {K[1][1]:.2f} ± {std['fy']:.2f}  "
             f"cx {K[0][2]:.2f} ± {std['cx']:.2f}  cy {K[1][2]:.2f} ± {std['cy']:.2f} px",
             "dist " + " ".join(f"{d:.5g}" for d in block["dist"]),
             f"{block['views']} views, {block['corners']} points, RMS {block['reprojection_rms_px']:.3f} px,"
             f" leave-one-view-out {block['lovo_rms_px'] or float('inf'):.3f} px, coverage "
             f"{block['coverage']['fraction']:.0%}"]
    lines += [f"WARNING: {w}" for w in block["warnings"]]
    return "\n".join(lines)


def run(args) -> int:
    import json
    import os
    import sys
    from pathlib import Path
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from calib.atomic import write_json_atomic
    from perception.cli.detect import read_grey
    from perception.intrinsics import (MIN_VIEWS_USABLE, CalibrationFailed, calibrate_views,
                                       coverage_plot, detect_views)
    import matplotlib  # noqa: F401  (the coverage plot: a missing extra is named before any work)
    board = _board(args)
    images = [(path, read_grey(path)) for path in args.images]
    if args.dot_mm is not None and not 0 < args.dot_mm < args.square_mm * 2:
        raise InputError(f"--dot-mm must be > 0 and smaller than the spacing, got {args.dot_mm}",
                         field="--dot-mm")
    views = detect_views(board, images, args.dot_mm)
    if len(views) < MIN_VIEWS_USABLE:
        raise InputError(f"the {args.board} board ({args.squares[0]}×{args.squares[1]}) was found "
                         f"in {len(views)} of {len(images)} images; at least {MIN_VIEWS_USABLE} "
                         "views are needed", source=args.images[0] if len(images) == 1 else None,
                         field="--board")
    try:
        report = calibrate_views(views, model=args.model)
    except CalibrationFailed as exc:
        log.error("intrinsics: %s", exc)
        print(f"sortcal intrinsics: not converged: {exc}", file=sys.stderr)
        return 3
    block = report.camera_block()
    out = Path(args.output)
    plot = out.with_suffix(".coverage.png")
    block["coverage_plot"] = plot.name
    tmp = plot.with_name(plot.name + ".tmp.png")
    coverage_plot(report, tmp)      # before the camera file: a failure here leaves no CAMERA.json
    os.replace(tmp, plot)
    write_json_atomic(out, {"camera": block})
    print(json.dumps(block) if args.json else summary(block), flush=True)
    return 3 if block["warnings"] else 0
