"""studies.bench.lens_ab runs another revision's runtime next to this tree's and names any
difference in what their frames produce."""
import dataclasses
import logging

from studies.bench.base_tree import PREFIX
from studies.bench.lens_ab import PACKAGES, ab_pass, import_base
from studies.bench.miss_retest import with_lens
from studies.bench.runtime import lattice_stream
from studies.stream import truth_calibration


def test_the_base_runtime_is_the_revisions_own_and_differences_are_named():
    logging.disable(logging.WARNING)
    try:
        base_calfile, base_pipeline = import_base("HEAD", PACKAGES, ["calib.calfile", "runtime.pipeline"])
        from runtime.pipeline import Sorter
        cal = with_lens(truth_calibration(0), "rational")
        frames = lattice_stream(cal, 90)          # the dense frames of lens_ab (its first 90)
        base = base_pipeline.Sorter(base_calfile.calibration_from_dict(cal.to_dict()), pick_classes=[1])
        assert type(base.tf.camera).__module__ == PREFIX + "kinematics.camera"
        assert base.tf.camera.normalized.__module__ == PREFIX + "kinematics.camera"
        ta, tb, problems, worst = ab_pass((base, Sorter(cal, pick_classes=[1])), frames)
        assert problems == [] and worst == 0.0 and len(ta) == len(tb) == 40
        # a lens 0.3 % stronger: the same tracks, positions off by more than the tolerance
        cam = cal.camera
        other = dataclasses.replace(cal, camera=dataclasses.replace(cam, dist=cam.dist * 1.003))
        _, _, problems, worst = ab_pass((Sorter(cal, pick_classes=[1]), Sorter(other, pick_classes=[1])),
                                        frames)
        assert worst > 1e-3 and problems[-1].startswith("retired positions differ by up to")
    finally:
        logging.disable(logging.NOTSET)
