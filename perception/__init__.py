"""sortcal perception: camera images → what calibration and runtime consume.

Modules (one job each):

* :mod:`perception.camera` — the reference cameras; the model is :class:`kinematics.camera.Camera`.
* :mod:`perception.boards`, :mod:`perception.intrinsics` — calibration boards and ``sortcal intrinsics``.
* :mod:`perception.render` — synthetic belt frames (coal/gangue lumps), round targets and
  ChArUco views, each with ground truth.
* :mod:`perception.charuco` — ChArUco detection and intrinsic calibration.
* :mod:`perception.sightings` — board poses and round targets → docs/spec.md §3 ``sight`` observations.
* :mod:`perception.lumps` — lump segmentation, sub-pixel centroid, size, border flag, features
  (a package: the detector, measurement, refinement, pairs, bands, veins, coarse cut and helpers,
  one module each; its ``__init__`` lists them).
* :mod:`perception.classify` — coal/gangue classifier (QDA) and the plug-in interface.
* :mod:`perception.evaluate` — scoring detections against rendered ground truth.
* :mod:`perception.cli` — ``sortcal detect``, ``train-classifier`` (and ``intrinsics``).
Benchmarks of the perception goals live outside the package: ``python -m studies.bench.perception``.
"""

# the calibration boards sortcal intrinsics reads (here, so that the command line needs no numpy)
BOARD_KINDS = ("charuco", "chessboard", "circles", "acircles")
MAX_SQUARES = 100     # per side: larger boards are no real board (and take minutes to build)
