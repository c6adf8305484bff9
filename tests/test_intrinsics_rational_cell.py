"""A wide-angle cell whose true lens is rational (8 coefficients): `sortcal intrinsics` on
rendered chessboard views selects the rational model, and its camera block (with covariance)
goes through `calibrate` and `predict`; held-out errors against the cell's truth are as good as
on the same cell with a five-coefficient lens (issue 13, distortion models downstream)."""
from __future__ import annotations

import copy
import csv
import json

import cv2
import numpy as np
import pytest

from calib.calfile import load_calibration
from calib.cli import main
from studies.bench.intrinsics import BOARDS, synthetic_views
from studies.cell import make_cell
from studies.evaluate import physical_errors_mm, summarize

# 8 mm lens on a 2×2-binned-like sensor (14.4 µm pixels, 864 × 683): f = 556 px, image corners
# at r ≈ 1 (normalised), where a polynomial k1..k3 no longer fits the lens
WIDE = {"focal_mm": 8.0, "pixel_um": 14.4, "image_size": (864, 683)}
LENSES = {"rational": (5.0, 2.0, 3e-4, -2e-4, 0.1, 5.4, 3.0, 0.5),      # typical wide-angle fit
          "five": (-0.25, 0.06, 3e-4, -2e-4, 0.0)}


def run_lens(tmp_path, name, seed=3):
    cell = make_cell(seed=seed, dist=LENSES[name], n_validation=120, **WIDE)
    images = []
    synthetic_views(BOARDS["chessboard"], cell.camera, 12, seed=1, images=images, depth_mm=(200, 260),
                    corner_views=4, corner_at=0.07)
    paths = []
    for i, img in enumerate(images):
        paths.append(str(tmp_path / f"{name}{i:02d}.png"))
        cv2.imwrite(paths[-1], img)
    cam_path = tmp_path / f"{name}_camera.json"
    code = main(["intrinsics", *paths, "--board", "chessboard", "--squares", "10", "7",
                 "--square-mm", "15", "-o", str(cam_path)])
    camera = json.loads(cam_path.read_text())["camera"]
    errors = {}
    for label, block in (("truth", cell.camera.to_dict()), ("intrinsics", camera)):
        doc = copy.deepcopy(cell.session)
        doc["camera"] = block
        (tmp_path / f"{name}_{label}_session.json").write_text(json.dumps(doc))
        cal_path = tmp_path / f"{name}_{label}_cal.json"
        assert main(["calibrate", str(tmp_path / f"{name}_{label}_session.json"), "-o", str(cal_path),
                     "--quiet"]) == 0
        errors[label] = physical_errors_mm(load_calibration(cal_path), cell)
    return code, camera, errors, cell


@pytest.mark.slow
def test_rational_lens_through_intrinsics_calibrate_and_predict(tmp_path):
    code, camera, err, cell = run_lens(tmp_path, "rational")
    assert code == 0 and camera["model"] == "rational" and len(camera["dist"]) == 8
    assert camera["covariance"]["names"][-3:] == ["k4", "k5", "k6"]
    assert abs(camera["K"][0][0] / cell.camera.K[0, 0] - 1) < 0.01
    code5, camera5, err5, _ = run_lens(tmp_path, "five")
    assert code5 == 0 and len(camera5["dist"]) == 5
    rational, five = summarize(err["intrinsics"]["error_mm"]), summarize(err5["intrinsics"]["error_mm"])
    truth = summarize(err["truth"]["error_mm"])
    assert rational["n_missing"] == 0 and five["n_missing"] == 0
    # as good as the five-coefficient cell, and as good as knowing the true lens
    assert rational["p95_mm"] <= 1.1 * five["p95_mm"] and rational["p95_mm"] <= 1.1 * truth["p95_mm"]
    # predict through the command line with the rational calibration: the same targets
    rows = cell.sightings_rows()
    with open(tmp_path / "s.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    assert main(["predict", str(tmp_path / "rational_intrinsics_cal.json"), str(tmp_path / "s.csv"),
                 "-o", str(tmp_path / "p.csv")]) == 0
    with open(tmp_path / "p.csv") as fh:
        u95 = np.array([float(r["u95_mm"]) for r in csv.DictReader(fh)])
    # the rational covariance reaches u95 through the refits (one pair per direction)
    from calib.intrinsic_uncertainty import EXTRA_KEY, camera_directions
    from calib.predict import SightingRows, predict
    cal = load_calibration(tmp_path / "rational_intrinsics_cal.json")
    assert len(cal.extra[EXTRA_KEY]) == len(camera_directions(cal.camera)) >= 8
    cal.extra.pop(EXTRA_KEY)
    without = predict(cal, SightingRows.from_dicts(rows))["u95_mm"]
    assert np.all(np.isfinite(u95)) and np.all(u95 >= without - 1e-4) and np.mean(u95) > np.mean(without)
    inside = np.mean(err["intrinsics"]["error_mm"] <= u95)
    print(f"held-out p95/max mm: rational lens {rational['p95_mm']:.3f}/{rational['max_mm']:.3f} "
          f"(true lens given: {truth['p95_mm']:.3f}/{truth['max_mm']:.3f}); five-coefficient lens "
          f"{five['p95_mm']:.3f}/{five['max_mm']:.3f}; mean u95 {np.mean(u95):.3f} mm "
          f"({np.mean(without):.3f} without the intrinsics term); error ≤ u95 for {inside:.0%}")


def test_a_lens_that_folds_inside_the_image_is_used_within_its_valid_region():
    """A k3 fit to views that miss the corners of a wide image (measured: k1 −0.203, k2 0.040,
    k3 −0.010 for a true (−0.20, 0.03, 0) lens) folds before the image corners. The readers take
    it with the disc where it inverts monotonically (the fold is at r_d = max of r·radial(r),
    computed here independently) and refuse the corners; a fit whose own board points lie beyond
    the fold is not usable downstream."""
    from calib.session import _Where, check_camera
    from kinematics.camera import Camera
    from perception.intrinsics import invertibility_problem
    K = np.array([[556.3, 0, 431.5], [0, 556.3, 341.0], [0, 0, 1]])
    dist = [-0.203, 0.04, 0, 0, -0.01]
    cam = check_camera(Camera(K, dist, WIDE["image_size"]), _Where("x"))
    r = np.linspace(0, 1.5, 150001)
    r_d = r * (1 - 0.203 * r ** 2 + 0.04 * r ** 4 - 0.01 * r ** 6)
    fold_px = 556.3 * r_d[np.argmax(np.diff(r_d) <= 0)]
    assert fold_px - 5 < cam.valid_radius_px <= fold_px < np.hypot(431.5, 341.0)
    assert np.isnan(cam.normalized_rays([[0.0, 0.0]])).all()              # the corner: refused
    inside = [[431.5 + 0.99 * cam.valid_radius_px, 341.0]]
    xy = cam.normalized_rays(inside)
    assert np.abs(cam.project(np.column_stack([xy, [1.0]])) - inside).max() < 1e-9
    assert invertibility_problem(K, dist, WIDE["image_size"], points=inside) is None
    text = invertibility_problem(K, dist, WIDE["image_size"], points=[[5.0, 5.0], [431.5, 341.0]])
    assert "not usable downstream" in text and "folds inside its own data" in text
    assert check_camera(Camera(K, [-0.20, 0.03, 0, 0, 0.0], WIDE["image_size"]),
                        _Where("x")).valid_radius_px is None
