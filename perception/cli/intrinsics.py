"""``sortcal intrinsics IMAGE... --board KIND --squares C R --square-mm S -o CAMERA.json``.

Camera intrinsics from board images: detection, candidate distortion models chosen by
leave-one-view-out error, jackknife-scaled covariance, trust checks, coverage plot
(CAMERA.coverage.png next to the output; none when the output is a device or FIFO such as
/dev/null). The output file is a session fragment
``{"camera": {...}}`` (docs/spec.md §13). Images may be grey, colour, 16-bit or float; ChArUco
and chessboard corners are refined by point symmetry. Exit status: 0 usable; 2 unusable input
(unreadable image, board not found in 3 distinct views); 3 written but not to be trusted (the
reasons are printed and stored under ``camera.warnings``, with ``camera.trusted`` false: `check`
and `calibrate` repeat them as warnings for a session holding that camera;
``camera.usable_downstream`` says whether calibrate and predict accept the lens at all).
"""
from __future__ import annotations

import argparse
import logging

from calib.errors import InputError
from calib.option_range import declare_ranges

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    from perception import BOARD_KINDS, MAX_SQUARES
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
    p.add_argument("--dictionary", help=f"ChArUco dictionary name (default {DEFAULT_DICTIONARY})")
    p.add_argument("--legacy-pattern", action="store_true",
                   help="ChArUco board from OpenCV < 4.6 or calib.io with an even number of rows")
    p.add_argument("--dot-mm", type=float, metavar="D",
                   help="circle grids: dot diameter, mm; the dot centroids are then corrected to "
                        "the images of the dot centres (perspective)")
    p.add_argument("--model", choices=("k1k2", "k3", "rational", "prism"),
                   help="force a distortion model (default: chosen by leave-one-view-out error)")
    p.add_argument("-o", "--output", required=True, metavar="CAMERA.json")
    p.add_argument("--json", action="store_true", help="print the camera block as JSON")
    declare_ranges(p, {"squares": (2, MAX_SQUARES), **BOARD_SIZES_MM})
    p.set_defaults(func=run)


# a board's lengths, mm, both ends included (a 1e-300 mm square is no board one can print)
BOARD_SIZES_MM = {"square_mm": (0.01, 10_000.0), "marker_mm": (0.01, 10_000.0),
                  "dot_mm": (0.01, 10_000.0)}


DEFAULT_DICTIONARY = "DICT_6X6_250"
BOARD_OPTIONS = {"marker_mm": ("charuco",), "dictionary": ("charuco",),
                 "legacy_pattern": ("charuco",), "dot_mm": ("circles", "acircles")}


def _board(args):
    import cv2
    from perception.boards import Board
    for name, kinds in BOARD_OPTIONS.items():
        given = getattr(args, name) is not None and getattr(args, name) is not False
        if given and args.board not in kinds:       # (`0 in (None, False)`: --marker-mm 0 passed)
            raise InputError(f"only for a {' or '.join(kinds)} board (this one is a "
                             f"{args.board}: it would be ignored)", field="--" + name.replace("_", "-"))
    dictionary = args.dictionary or DEFAULT_DICTIONARY
    known = str(dictionary).startswith("DICT_") and isinstance(
        getattr(cv2.aruco, str(dictionary), None), int)     # 'CharucoBoard' is no dictionary
    if args.board == "charuco" and not known:
        raise InputError(f"unknown ArUco dictionary {dictionary!r} (a name such as "
                         f"{DEFAULT_DICTIONARY})", field="--dictionary")
    try:
        return Board(args.board, tuple(args.squares), args.square_mm, args.marker_mm,
                     dictionary, args.legacy_pattern)
    except ValueError as exc:
        raise InputError(str(exc), field="--board") from None


def read_board_image(path: str):
    """An image file as greyscale uint8 for the board detectors: colour is converted to grey,
    16-bit and floating-point images are scaled by their maximum (board points do not move
    under a global intensity scale); InputError if unreadable or empty."""
    import cv2
    import numpy as np
    from pathlib import Path
    if Path(path).is_dir():
        raise InputError("is a directory, expected an image file (give the files: DIR/*.png)",
                         source=path)
    if not Path(path).is_file():
        raise InputError("no such image file", source=path)
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None or img.size == 0:
        raise InputError("cannot read as an image", source=path)
    if img.ndim == 3:
        if img.shape[2] not in (1, 3, 4):
            raise InputError(f"expected 1, 3 or 4 channels, got {img.shape[2]}", source=path)
        img = img[..., 0] if img.shape[2] == 1 else cv2.cvtColor(
            img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        f = img.astype(np.float64)
        top = float(np.nanmax(f)) if np.isfinite(f).any() else 0.0
        if not top > 0 or not np.isfinite(f).all():
            raise InputError(f"{img.dtype} pixels that are not finite and positive somewhere",
                             source=path)
        log.info("%s: %s pixels scaled by 255 / %g to 8 bits", path, img.dtype, top)
        img = np.clip(np.round(f * (255.0 / top)), 0, 255).astype(np.uint8)
    from perception.boards import MIN_IMAGE_SIDE_PX
    if min(img.shape[:2]) < MIN_IMAGE_SIDE_PX:
        raise InputError(f"{img.shape[1]} × {img.shape[0]} px: too small to show a calibration "
                         f"board (at least {MIN_IMAGE_SIDE_PX} px a side)", source=path)
    return img


def _not_found_hint(board, images) -> str:
    """What the images do show when the board was found in none of them (charuco: which
    dictionary the markers come from)."""
    import cv2
    if board.kind != "charuco":
        inner = " (inner corners are squares − 1 per side)" if board.kind == "chessboard" else ""
        return (f"; check --board and --squares{inner}, and that the whole board is in the image")
    name, img = images[0]
    found = {}
    for d in (n for n in dir(cv2.aruco) if n.startswith("DICT_") and "APRILTAG" not in n):
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, d)))
        _, ids, _ = det.detectMarkers(img)
        if ids is not None and len(ids) >= 4:
            found[d] = len(ids)
    if board.dictionary in found:
        return (f"; {found[board.dictionary]} {board.dictionary} markers are visible in {name}: "
                f"check --squares C R (columns, rows; try {board.squares[1]} {board.squares[0]}) "
                "and --legacy-pattern")
    if found:
        most = max(found.values())
        names = [d for d, n in found.items() if n == most]
        return (f"; no {board.dictionary} markers in {name}, but {most} of "
                f"{' / '.join(names)}: give that --dictionary")
    return f"; no ArUco markers of any predefined dictionary in {name}"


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
    lines.append("usable downstream: " + usable_text(block))
    lines += [f"WARNING: {w}" for w in block["warnings"]]
    return "\n".join(lines)


def usable_text(block: dict) -> str:
    """Whether calibrate and predict take the lens, and where (its ``valid_radius_px`` disc)."""
    if not block["usable_downstream"]:
        return "NO (calibrate and predict refuse this lens)"
    radius = block.get("valid_radius_px")
    if radius is None:
        return "yes"
    return (f"yes, within {radius:.1f} px of the principal point (valid_radius_px: pixels beyond "
            "are refused)")


def run(args) -> int:
    import json
    import os
    import sys
    from pathlib import Path
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from calib.atomic import write_json_atomic
    from perception.intrinsics import (MIN_VIEWS_USABLE, CalibrationFailed, calibrate_views,
                                       detect_views, drop_repeated_views)
    import matplotlib  # noqa: F401  (the coverage plot: a missing extra is named before any work)
    board = _board(args)
    check_dot_mm(args)
    images = [(path, read_board_image(path)) for path in args.images]
    found = detect_views(board, images, args.dot_mm)
    views = drop_repeated_views(found)
    if len(views) < MIN_VIEWS_USABLE:
        repeats = (f" ({len(found) - len(views)} of them repeat another view: the same photo "
                   "or a board that did not move)" if len(views) < len(found) else "")
        hint = "" if len(found) else _not_found_hint(board, images)
        raise InputError(f"the {args.board} board ({args.squares[0]}×{args.squares[1]}) was found "
                         f"in {len(found)} of {len(images)} images{repeats}; at least "
                         f"{MIN_VIEWS_USABLE} distinct views are needed{hint}",
                         source=args.images[0] if len(images) == 1 else None, field="--board")
    try:
        report = calibrate_views(views, model=args.model)
    except CalibrationFailed as exc:
        log.error("intrinsics: %s", exc)
        print(f"sortcal intrinsics: not converged: {exc}", file=sys.stderr)
        if args.json:
            from calib.cli import json_error
            json_error(3, f"not converged: {exc}")
        return 3
    block = report.camera_block()
    block["trusted"] = not block["warnings"]     # what exit 3 says, in the file (spec §13)
    out = Path(args.output)
    block["coverage_plot"] = write_coverage_plot(report, out)
    write_json_atomic(out, {"camera": block})
    print(json.dumps(block) if args.json else summary(block), flush=True)
    if block["warnings"]:
        print(f"sortcal intrinsics: not to be trusted: {out} is written flagged (trusted: false, "
              "its warnings): check and calibrate repeat them for a session with this camera "
              "(exit 3)", file=sys.stderr)
        return 3
    return 0


def write_coverage_plot(report, out) -> str | None:
    """The coverage PNG beside a regular output file (``CAMERA.coverage.png``); its file name,
    or None when the output is a device or FIFO (``-o /dev/null``, ``/dev/stdout``): there is no
    folder of the user's to put it in (``/dev/null.coverage.png`` was written before)."""
    import os
    import sys

    from calib.atomic import is_device
    from perception.intrinsics import coverage_plot
    if is_device(out):
        print(f"sortcal intrinsics: {out} is not a regular file: no coverage plot written",
              file=sys.stderr)
        return None
    plot = out.with_suffix(".coverage.png")
    tmp = plot.with_name(f".{plot.name}.{os.getpid()}.tmp.png")
    try:
        coverage_plot(report, tmp)  # before the camera file: a failure here leaves no CAMERA.json
        os.replace(tmp, plot)
    finally:
        tmp.unlink(missing_ok=True)     # Ctrl-C or a full disk: no half-written plot left
    return plot.name


def check_dot_mm(args) -> None:
    """``--dot-mm`` must be positive and leave the dots apart: below the centre spacing of a
    symmetric grid (``--square-mm``) and below the nearest-neighbour distance √2 × ``--square-mm``
    of an asymmetric one (OpenCV's convention, :mod:`perception.boards`)."""
    import math
    if args.dot_mm is None:
        return
    if args.board == "acircles":
        nearest, what = args.square_mm * math.sqrt(2), "the nearest dots' distance √2 × --square-mm"
    else:
        nearest, what = args.square_mm, "the centre spacing --square-mm"
    if not 0 < args.dot_mm < nearest:
        raise InputError(f"the dot diameter {args.dot_mm:g} mm must be > 0 and smaller than "
                         f"{what} = {nearest:g} mm (--square-mm {args.square_mm:g}): dots that "
                         "large would touch", field="--dot-mm")
