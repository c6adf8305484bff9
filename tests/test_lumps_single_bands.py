"""Single lumps: the edge cut where glints lift a coal lump's local grey past the belt's."""
import numpy as np
import pytest

from perception.lumps import DetectorSettings, detect_lumps
from perception.lumps.refine import wrong_side_cells


def _glinted_coal(seed: int, density: float, at: tuple[int, int]):
    """A coal lump (grey 40, radius 70 px) on a belt (80), with a cluster of glints (grey
    200, ``density`` of the pixels within 22 px of ``at``) inside its outline near it;
    blurred σ 0.8 px, noise σ 2. Returns the image and the true centroid."""
    import cv2
    rng = np.random.default_rng(seed)
    H, W = 256, 320
    truth = np.zeros((H, W), np.uint8)
    cv2.circle(truth, (160, 128), 70, 1, -1)
    img = np.where(truth > 0, 40.0, 80.0).astype(np.float32)
    yy, xx = np.mgrid[:H, :W]
    near = (truth > 0) & ((xx - at[0]) ** 2 + (yy - at[1]) ** 2 < 22 ** 2)
    img[near & (rng.random((H, W)) < density)] = 200.0
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    m = cv2.moments(truth, binaryImage=True)
    return img, (m["m10"] / m["m00"], m["m01"] / m["m00"])


@pytest.mark.parametrize("seed,density,at", [(0, 0.3, (160, 73)), (1, 0.3, (160, 73)),
                                             (0, 0.5, (112, 160)), (1, 0.5, (112, 160))])
def test_glints_near_the_outline_do_not_turn_the_cut_round(seed, density, at):
    # the cells under the glints average lighter than the belt: a cut half way to that
    # mean took the dark surface between the glints for belt (0.5–0.8 px off before)
    img, (u, v) = _glinted_coal(seed, density, at)
    found = detect_lumps(img, DetectorSettings(belt_level=80.0))
    assert len(found) == 1
    assert np.hypot(found[0].u - u, found[0].v - v) < 0.2


def test_wrong_side_cells_are_found_only_where_the_grey_crossed_the_belt():
    region = np.zeros((20, 20), np.uint8)
    region[4:16, 4:16] = 255
    belt = np.full((20, 20), 80.0, np.float32)
    small = np.where(region > 0, 40.0, 80.0).astype(np.float32)
    lump = small.copy()
    assert wrong_side_cells(lump, small, region, region, belt) is None
    lump[8:10, 14:16] = 90.0                      # lifted past the belt by glints
    half, cells = wrong_side_cells(lump, small, region, region, belt)
    assert (cells[8:10, 14:16] > 0).all() and cells[4:7].max() == 0
    assert half[8, 15] == pytest.approx(20.0)     # half the lump's own contrast, 80 − 40
