"""Validated uncertainty of a joint calibration (``sortcal uncertainty``).

The pipeline, visible in :func:`calib.uncertainty.analysis.analyse`::

    ctx = build_context(session, cal)        # joint problem at the estimate, Laplace covariance
    post = MarginalPosterior(ctx)            # targets marginalised, vectorised over walkers
    run = sample(post.log_prob, post.ndim)   # emcee with convergence checks
    maps = grasp_error_maps(ctx, ...)        # 95 % grasp error over the belt, 3 heights
    nbt = next_best_touches(ctx, maps)       # where to touch next
    write_report(...)                        # HTML + summary.json
"""


def analyse(session, cal, **options):
    """Run the whole analysis (see :func:`calib.uncertainty.analysis.analyse`)."""
    from calib.uncertainty.analysis import analyse as _analyse
    return _analyse(session, cal, **options)


def write_report(result, directory) -> dict:
    """Write ``index.html`` and ``summary.json`` (see :mod:`calib.uncertainty.report`)."""
    from calib.uncertainty.report import write_report as _write
    return _write(result, directory)
