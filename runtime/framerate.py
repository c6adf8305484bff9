"""Frame-rate planning (paper §4.1, Eq. 17) and a corrected planner.

Paper, Eq. 17 as printed (docs/spec.md §9): ``FPS = V_C / (FOV − 2r) × 2 = 3.5`` frames/s with
V_C = 0.5 m/s and FOV = 0.7 m. That value needs r ≈ 207 mm; with the paper's own lumps
(60–200 mm, r ≤ 100 mm) the formula gives 2.0 fps. The text then sets 7 fps (twice 3.5), so the
printed number, the formula and the chosen rate disagree. :func:`paper_fps` reproduces the
formula as printed; :func:`paper_r_for_printed_value` shows which r the printed 3.5 implies.

Corrected planner (:func:`plan_frame_rate`). A lump of radius r is uncut while its centre is in
a window of ``W = FOV − 2r − V·t_exposure − 2·margin`` along the belt (the blur streak lengthens
the blob by V·t_exposure; the sieve margin shortens the window at both ends). Frames are
``V/fps`` mm of belt apart and the lump's phase is arbitrary, so the number of complete
sightings is at least ``floor(W·fps/V)``. Wanting ``n`` sightings gives ``fps ≥ n·V/W``.
Processing must keep up (``fps ≤ 1/t_processing`` for a sequential pipeline), exposure blur
must stay under a pixel budget, and the last sighting must be processed before the lump reaches
the robot (latency check). Units: mm, s, frames/s.
"""
from __future__ import annotations

import math


def paper_fps(belt_speed_mm_s: float, fov_mm: float, r_mm: float, per_pass: float = 2.0) -> float:
    """Eq. 17 as printed: ``V_C / (FOV − 2r) × 2`` (frames/s)."""
    return belt_speed_mm_s / (fov_mm - 2.0 * r_mm) * per_pass


def paper_r_for_printed_value(belt_speed_mm_s: float = 500.0, fov_mm: float = 700.0,
                              printed_fps: float = 3.5, per_pass: float = 2.0) -> float:
    """The lump radius (mm) for which Eq. 17 would give the printed value (≈ 207 mm)."""
    return 0.5 * (fov_mm - per_pass * belt_speed_mm_s / printed_fps)


def guaranteed_sightings(fps: float, belt_speed_mm_s: float, window_mm: float) -> int:
    """Smallest number of frames that catch a lump's centre inside a window of ``window_mm``
    (any phase); belt at ``belt_speed_mm_s`` > 0."""
    if window_mm <= 0:
        return 0
    return int(math.floor(window_mm * fps / belt_speed_mm_s + 1e-12))


def plan_frame_rate(belt_speed_mm_s: float, fov_mm: float, r_max_mm: float,
                    sightings: int = 2, exposure_s: float = 0.0, processing_s: float = 0.0,
                    margin_mm: float = 0.0, mm_per_px: float | None = None,
                    blur_budget_px: float = 1.0, distance_to_robot_mm: float | None = None,
                    fps_options=None) -> dict:
    """Plan the camera frame rate.

    belt_speed_mm_s: the line's *largest* belt speed; fov_mm: field of view along the belt;
    r_max_mm: largest lump radius; sightings: complete sightings wanted per lump (≥ 1; 2 or
    more lets the tracker confirm a lump and fuse); exposure_s, processing_s: camera exposure and
    per-frame processing time; margin_mm: sieve margin at each end; mm_per_px with
    blur_budget_px: blur check; distance_to_robot_mm: belt distance from the field's exit to the
    robot's workspace entry (latency check); fps_options: camera rates to choose from (default:
    integers). Returns a dict with ``fps_min``, ``fps`` (chosen), ``window_mm``,
    ``sightings_at_fps``, ``feasible`` and ``notes``.
    """
    v = float(belt_speed_mm_s)
    if not v > 0 or not fov_mm > 0 or r_max_mm < 0 or sightings < 1:
        raise ValueError("need belt speed > 0, field > 0, radius ≥ 0 and sightings ≥ 1")
    window = fov_mm - 2.0 * r_max_mm - v * exposure_s - 2.0 * margin_mm
    notes = []
    feasible = True
    if window <= 0:
        return {"fps_min": math.inf, "fps": None, "window_mm": window, "sightings_at_fps": 0,
                "feasible": False, "notes": ["the largest lump never fits uncut in the field"]}
    fps_min = sightings * v / window
    if fps_options is None:
        fps = float(math.ceil(fps_min - 1e-9))
        # an exact integer rate can land the phase on the window's ends: keep one spare frame
        # of margin only when the minimum is itself an integer
        if guaranteed_sightings(fps, v, window) < sightings:
            fps += 1.0
    else:
        ok = sorted(f for f in fps_options if guaranteed_sightings(f, v, window) >= sightings)
        fps = ok[0] if ok else None
        if fps is None:
            feasible = False
            notes.append("no offered frame rate gives the sightings wanted")
    if fps is not None and processing_s > 0 and fps > 1.0 / processing_s:
        feasible = False
        notes.append(f"processing {processing_s * 1e3:.1f} ms/frame cannot keep up with "
                     f"{fps:g} fps (max {1.0 / processing_s:.1f} fps)")
    blur_px = None
    if mm_per_px:
        blur_px = v * exposure_s / mm_per_px
        if blur_px > blur_budget_px:
            notes.append(f"exposure blur {blur_px:.2f} px exceeds the {blur_budget_px:g} px budget: "
                         f"expose ≤ {blur_budget_px * mm_per_px / v * 1e3:.2f} ms")
    if distance_to_robot_mm is not None and fps:
        latency_s = processing_s + 1.0 / fps
        if latency_s * v > distance_to_robot_mm:
            feasible = False
            notes.append("the last sighting arrives after the lump reached the robot")
    return {"fps_min": fps_min, "fps": fps, "window_mm": window,
            "sightings_at_fps": guaranteed_sightings(fps, v, window) if fps else 0,
            "blur_px": blur_px, "feasible": feasible, "notes": notes}


def paper_inconsistency_note(belt_speed_mm_s: float = 500.0, fov_mm: float = 700.0,
                             r_mm: float = 100.0) -> str:
    """One paragraph stating the Eq. 17 inconsistency with numbers (docs/spec.md §9)."""
    return (f"Eq. 17 as printed, V_C/(FOV - 2r) x 2 with V_C = {belt_speed_mm_s / 1e3:g} m/s, "
            f"FOV = {fov_mm / 1e3:g} m and the paper's largest lump r = {r_mm:g} mm, gives "
            f"{paper_fps(belt_speed_mm_s, fov_mm, r_mm):.2f} fps, not the printed 3.5; 3.5 needs "
            f"r = {paper_r_for_printed_value(belt_speed_mm_s, fov_mm):.0f} mm. The paper then "
            "sets 7 fps (twice 3.5).")
