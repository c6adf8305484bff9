"""Faults the board sweep found (round 10, ``python -m studies.bench.board_sweep``): each case as
a fast check on stored detections or projected points."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from perception.intrinsics import Fit, Views, covariance, fit_model, trust_warnings

DATA = Path(__file__).parent / "data" / "rendered"


def _partial_charuco_views() -> Views:
    d = json.loads((DATA / "charuco_partly_out_of_view.json").read_text())
    pixels, board = [], []
    for v in d["views"]:
        ids = np.asarray(v["ids"])
        pixels.append(np.asarray(v["pixels"], float))
        board.append(np.column_stack([30.0 * (ids % 7 + 1), 30.0 * (ids // 7 + 1), np.zeros(len(ids))]))
    return Views(pixels, board, [f"view{i:02d}" for i in range(len(pixels))], tuple(d["image_size"]))


def test_covariance_does_not_depend_on_the_board_units():
    """A ChArUco board partly out of view (the sweep's case): the pseudo-inverse of the unscaled
    normal matrix gave the prism fit σ(cx) 0.0062 px with the board in mm and 0.00018 px in
    metres (the truth is ≈ 4 px: directions were dropped; in the command's own run a variance
    came out negative, σ NaN, and writing the file ended in a traceback). The same views in
    other units are the same information: σ of fx, fy, cx, cy within 1 %, every model."""
    views = _partial_charuco_views()
    metres = Views(views.pixels, [b / 1000 for b in views.board_mm], views.names, views.image_size)
    for model in ("k3", "rational", "prism"):
        sig = [np.sqrt(np.diag(covariance(fit_model(v, model), v))[:4]) for v in (views, metres)]
        assert np.all(np.isfinite(sig[0])), model
        np.testing.assert_allclose(sig[1], sig[0], rtol=0.01, err_msg=model)
        if model == "prism":       # its principal point is weakly determined (k3: 0.2 px)
            assert np.min(sig[0][2:]) > 1.0, sig[0]


def test_an_undetermined_focal_length_is_a_warning_not_a_pass():
    """σ(f) NaN (a negative variance) must not slip through the σ(f)/f check as NaN > limit is
    false."""
    views = _partial_charuco_views()
    fit = fit_model(views, "k3")
    cov = covariance(fit, views)
    cov[0, 0] = -1.0
    fit = Fit(fit.model, fit.K, fit.dist, fit.rms_px, fit.rvecs, fit.tvecs, cov,
              lovo_px=np.full(len(views), fit.rms_px))
    from perception.intrinsics import coverage
    warns = trust_warnings(fit, views, coverage(views), {"k3": fit}, "k3")
    assert any("focal length undetermined" in w for w in warns), warns


def test_boards_printed_white_on_black_are_found():
    """ChArUco markers and circle-grid dots are read dark-on-light only: a board printed white
    on black was 'no ArUco markers of any predefined dictionary' (exit 2). Now found on the
    inverted image: the same points as the board printed black on white."""
    from perception.boards import Board, render_view
    from studies.bench.intrinsics import MILD, board_poses
    for board in (Board("charuco", (8, 6), 30.0, 22.0, "DICT_5X5_100"), Board("circles", (9, 7), 15.0)):
        rvec, tvec = board_poses(board, MILD, 1, np.random.default_rng(3), depth_mm=(500, 500))[0]
        img = render_view(board, MILD, rvec, tvec, supersample=1)
        plain, inverted = board.detect(img), board.detect(255 - img)
        assert len(plain) >= 30 and len(inverted) == len(plain), board.kind
        np.testing.assert_allclose(inverted.board_mm, plain.board_mm)
        assert np.max(np.abs(inverted.pixels - plain.pixels)) < 0.05, board.kind


def test_a_misread_grid_is_refused_by_name():
    """findChessboardCornersSB returned 9 points of no grid on a 4 × 4 board (neighbouring
    spacings 52 and 29 px); the view was used, dragged the fit (held-out RMS of two good views
    12–46 px, refused with it) and made the two-camera test call the views two cameras."""
    import logging

    import cv2

    from perception.boards import Board
    from perception.intrinsics import detect_views
    img = cv2.imread(str(DATA / "chessboard4x4_misread.png"), cv2.IMREAD_GRAYSCALE)
    board = Board("chessboard", (4, 4), 40.0)
    det = board.detect(img)
    assert len(det) == 0 and "no grid" in det.refused
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logging.getLogger("perception.intrinsics").addHandler(handler)
    try:
        detect_views(board, [("misread.png", img)])
    finally:
        logging.getLogger("perception.intrinsics").removeHandler(handler)
    assert any("misread.png" in r.getMessage() and "no grid" in r.getMessage() for r in records)


def test_true_grids_pass_the_spacing_check_at_steep_tilt_and_strong_lens():
    """Perspective and lens change a grid's spacing gradually: every grid board projected at
    tilts up to 0.8 rad through the strong webcam lens and the mild one passes."""
    import cv2

    from perception.boards import Board, uneven_grid
    from studies.bench.intrinsics import MILD, STRONG, board_poses
    for board in (Board("chessboard", (10, 7), 15.0), Board("chessboard", (4, 4), 40.0),
                  Board("circles", (9, 7), 15.0), Board("acircles", (5, 9), 10.0)):
        for cam in (MILD, STRONG):
            for rvec, tvec in board_poses(board, cam, 12, np.random.default_rng(1), tilt_rad=0.8,
                                          corner_views=4):
                uv = cv2.projectPoints(board.points_mm(), rvec, tvec, cam.K, cam.dist)[0].reshape(-1, 2)
                staggered = board.kind == "acircles"
                assert uneven_grid(uv, board.pattern_size, staggered) is None, (board.kind, board.squares)


def _dense_covariance(fit, views):
    """The definition: σ² (AᵀA)⁻¹ over intrinsics and every pose, by the SVD of the dense,
    column-scaled Jacobian A (slow; the reference for :func:`covariance`)."""
    import cv2

    from perception.intrinsics import free_dist
    cols = [6, 7, 8, 9] + [10 + i for i in free_dist(fit.model)]
    n_int, n_v = len(cols), len(views)
    rows, res = [], []
    for i in range(n_v):
        d = np.zeros(14)
        d[:len(fit.dist)] = fit.dist
        proj, J = cv2.projectPoints(views.board_mm[i], fit.rvecs[i], fit.tvecs[i], fit.K, d)
        block = np.zeros((len(J), n_int + 6 * n_v))
        block[:, :n_int], block[:, n_int + 6 * i:n_int + 6 * i + 6] = J[:, cols], J[:, :6]
        rows.append(block)
        res.append((proj.reshape(-1, 2) - views.pixels[i]).ravel())
    A, r = np.vstack(rows), np.concatenate(res)
    scale = np.linalg.norm(A, axis=0)
    _, s, Vt = np.linalg.svd(A / scale, full_matrices=False)
    W = Vt[:, :n_int] / scale[:n_int] / s[:, None]
    return W.T @ W * float(r @ r) / (len(r) - A.shape[1])


def test_covariance_equals_its_definition_on_many_good_views():
    """20 projected views of a chessboard (noise 0.05 px): the pseudo-inverse of the normal
    matrix gave the rational model σ(fx) 0.80 px for the definition's 1.18 here (on 50 such
    views 0.038 for 0.44); the reduced Jacobian's SVD equals the definition for every model."""
    from studies.bench.intrinsics import BOARDS, MILD, projected_views
    views = projected_views(BOARDS["chessboard"], MILD, 16, seed=1, corner_views=4)
    for model in ("k1k2", "k3", "rational", "prism"):
        fit = fit_model(views, model)
        ours, ref = covariance(fit, views), _dense_covariance(fit, views)
        np.testing.assert_allclose(np.diag(ours), np.diag(ref), rtol=1e-4, err_msg=model)
