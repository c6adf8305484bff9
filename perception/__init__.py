"""sortcal perception: camera images → what calibration and runtime consume.

Modules (one job each):

* :mod:`perception.camera` — pinhole + distortion model, the docs/spec.md §3 ``camera`` block.
* :mod:`perception.render` — synthetic belt frames (coal/gangue lumps), round targets and
  ChArUco views, each with ground truth.
* :mod:`perception.charuco` — ChArUco detection and intrinsic calibration.
* :mod:`perception.sightings` — board poses and round targets → docs/spec.md §3 ``sight`` observations.
* :mod:`perception.lumps` — lump segmentation, sub-pixel centroid, size, border flag, features.
* :mod:`perception.classify` — coal/gangue classifier (QDA) and the plug-in interface.
* :mod:`perception.evaluate` — scoring detections against rendered ground truth.
* :mod:`perception.cli` — ``sortcal detect``.
Benchmarks of the perception goals live outside the package: ``python -m studies.bench.perception``.
"""
