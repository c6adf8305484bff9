"""ViSP's four real photos of a 6 × 6 circle grid (tests/data/circles, GPL-2, no published
calibration): `sortcal intrinsics --board circles` as a new user runs it, and
find_round_targets with its defaults on the same photos."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.cli import main as sortcal_main
from perception.boards import Board
from perception.sightings import find_round_targets

DATA = Path(__file__).parent / "data" / "circles"
FILES = sorted(DATA.glob("grid36-*.png"))
ARGS = ["--board", "circles", "--squares", "6", "6", "--square-mm", "28.575"]
GRID = Board("circles", (6, 6), 28.575)


def _run(tmp_path, images, *extra):
    out = tmp_path / "camera.json"
    code = sortcal_main(["intrinsics", *map(str, images), *ARGS, "-o", str(out), *extra])
    return code, (json.loads(out.read_text())["camera"] if out.exists() else None)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_round_targets_with_their_defaults_find_every_dot(path):
    """All 36 dots, each within 0.5 px of findCirclesGrid's blob centre (measured: median
    0.05–0.08 px, max 0.45). The base code, one contrast level against an image-wide background
    (the default max_area_px's 700 px disc on a 640 × 480 photo), joined a dot of grid36-01 to
    the shadow below the paper: 35 found."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    grid = GRID.detect(img).pixels
    found = np.array([(t.u, t.v) for t in find_round_targets(img)])
    assert len(grid) == 36 and len(found) == 36
    d = np.linalg.norm(found[:, None] - grid[None], axis=2)
    assert np.all(d.min(axis=0) < 0.5) and len(set(d.argmin(axis=0))) == 36


def test_real_circle_grid_calibrates_flagged_and_rotates_as_it_must(tmp_path):
    """Four views: exit 3 (too few views, f uncertain), all 144 dots used, fx 549.5, fy 541.9
    ± 7.5 (measured). The same photos turned 90° clockwise give fx and fy swapped and the
    principal point mapped (cx' = 479 − cy, cy' = cx) within 0.1 σ: the result is the
    camera's, not the pixel grid's."""
    code, cam = _run(tmp_path, FILES)
    assert code == 3 and cam["views"] == 4 and cam["corners"] == 144
    assert any("too few views" in w for w in cam["warnings"])
    turned = []
    for p in FILES:
        turned.append(tmp_path / f"r_{p.name}")
        cv2.imwrite(str(turned[-1]), cv2.rotate(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE),
                                                cv2.ROTATE_90_CLOCKWISE))
    code_r, rot = _run(tmp_path, turned)
    (fx, _, cx), (_, fy, cy) = cam["K"][0], cam["K"][1]
    want = np.array([fy, fx, 479 - cy, cx])
    got = np.array([rot["K"][0][0], rot["K"][1][1], rot["K"][0][2], rot["K"][1][2]])
    sigma = np.array([cam["std"][k] for k in ("fy", "fx", "cy", "cx")])
    assert code_r == 3 and rot["image_size"] == [480, 640]
    assert np.all(np.abs(got - want) < 0.1 * sigma), (got, want, sigma)


def test_the_wrong_grid_kind_is_refused_naming_it(tmp_path, capsys, caplog):
    """--board acircles on the symmetric grid: found in none (exit 2 naming --board), each
    photo logged with what the detector needs, in words ("an asymmetric circle grid", not
    the option's value)."""
    out = tmp_path / "camera.json"
    args = ["--board", "acircles", "--squares", "6", "6", "--square-mm", "28.575"]
    code = sortcal_main(["intrinsics", *map(str, FILES), *args, "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists() and "--board" in err and "found in 0 of 4" in err
    said = " ".join(r.getMessage() for r in caplog.records)
    assert said.count("an asymmetric circle grid is found only with all its points in view") == 4


PLATE = sorted(DATA.glob("mire2-*.png"))


@pytest.mark.parametrize("path", PLATE, ids=lambda p: p.name)
def test_light_dots_on_a_dark_plate_in_clutter(path):
    """ViSP's hand-held plate (four light dots, 6–12 px across, around a light ellipse) in
    front of a cluttered scene, `dark=False, min_area_px=20`: the five targets and nothing
    else. The base code found 3, 0 and 2 in these frames: the dots lie inside a hole of the
    light box around the plate (only outermost outlines were taken), some joined the plate
    where the light brightens it, and targets under ~6 px across had no core and were dropped
    whatever min_area_px said. Over the 501 frames (measured): all five in 480 (base 292), and
    a light blob of the clutter (a poster detail, a hubcap, a face) taken as a target in 76
    (base 0)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    found = find_round_targets(img, dark=False, min_area_px=20)
    assert len(found) == 5, [(round(t.u), round(t.v), round(t.area_px)) for t in found]
    big = max(found, key=lambda t: t.area_px)
    dots = [t for t in found if t is not big]
    assert all(big.area_px > 5 * t.area_px for t in dots)
    hull = cv2.convexHull(np.array([(t.u, t.v) for t in dots], np.float32))
    assert len(hull) == 4 and cv2.pointPolygonTest(hull, (big.u, big.v), True) > 0.5 * big.axes_px[1]
    assert all(np.hypot(t.u - big.u, t.v - big.v) < 2.5 * big.axes_px[0] for t in dots)
