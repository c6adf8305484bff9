"""Guided commissioning: where to place the next target and touch it, until the cell is good
enough (``sortcal commission next``, ``sortcal commission serve``; docs/spec.md §11).

The pipeline, visible in :func:`calib.commission.advice.advise`::

    basis = fitted_basis(session) or nominal_basis(session)   # estimate + covariance
    wmap = workspace_map(basis, layout)                        # worst 95 % grasp error now
    steps = candidate_steps(basis, wmap, layout, heights)     # place (y, height) + touch xs
    k, after = choose_step(wmap, steps, basis.Sigma)           # worst + mean of the map
    advice_document(...)                                       # sortcal-advice/1
"""
