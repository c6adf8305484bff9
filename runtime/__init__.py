"""sortcal runtime: what the sorting program imports on the line.

Light on purpose: numpy, ctypes and the light sortcal modules only (``calib.calfile``,
``calib.native``, ``kinematics.delta/camera/belt``); scipy's ``linear_sum_assignment`` is
imported when a tracker is built (not inside a frame), with a greedy fallback without scipy.

Modules, one job each:

- :mod:`runtime.transform` — detection (pixel or camera_xyz) → belt (parallax at the lump's
  height) → robot frame at any later encoder reading;
- :mod:`runtime.sieve` — drop lumps cut by the image edge (bounding-box rule, default; the
  paper's centroid-in-[r, L − r] rule);
- :mod:`runtime.framerate` — the paper's Eq. 17 as printed and a corrected planner;
- :mod:`runtime.paper_rule` — the paper's Eq. 18 de-duplication rule;
- :mod:`runtime.tracker` — our belt tracker (one target per lump), with its settings
  (:mod:`runtime.tracker_config`) and track table (:mod:`runtime.tracks`);
- :mod:`runtime.native` — the C binding of the tracker's per-frame kernel (``tracker_kernel.c``,
  ctypes; built once by gcc, cached; without it the tracker runs its numpy path, with identical
  results); :mod:`runtime.dedup` re-exports the old names;
- :mod:`runtime.motion` — trapezoidal motion-time model of the Delta, intercept solver;
- :mod:`runtime.targeting` — the target queue (the paper's information database), pick plans;
- :mod:`runtime.safety` — the one gate every robot command passes through;
- :mod:`runtime.pipeline` — :class:`~runtime.pipeline.Sorter`, the per-frame entry point;
- :mod:`runtime.replay`, :mod:`runtime.cli` — ``sortcal replay`` and ``sortcal run``. Benchmarks live in
  ``studies/bench/runtime.py`` (``python -m studies.bench.runtime``).

Typical use (time stamps are required to plan picks: belt speed comes from the encoder and
the clock only)::

    from calib.calfile import load_calibration
    from runtime.pipeline import Sorter

    sorter = Sorter(load_calibration("cal.json"), pick_classes=[1])   # 1 = gangue
    for frame in camera:                      # u, v, radius_px, height_mm, class code arrays
        sorter.frame(frame.encoder, frame.u, frame.v, frame.r, frame.h, frame.cls, t_s=frame.t_s)
        if robot.idle():
            enc, t = robot.encoder(), robot.clock()
            pick = sorter.plan(robot.joints_deg(), encoder_now=enc, t_s=t)   # target stays queued
            pick = sorter.dispatch(pick, robot.joints_deg(), robot.encoder(), robot.clock())
            if pick is not None:              # re-checked with the latest reading; dequeued
                # form A (conveyor-tracking controller): pick.belt_mm at pick.encoder_grasp
                # form B (point-to-point controller): pick.command.cmd_mm at pick.t_grasp_s
                ok = robot.move_and_grasp(pick)
                sorter.report(pick, ok, robot.encoder())   # a miss is re-queued if reachable

:mod:`runtime.picks` documents the pick and writes the picks file (docs/spec.md §10);
:mod:`runtime.belt_motion` measures the belt; :mod:`runtime.scheduler` orders the picks.
"""
