"""The study's vocabulary: methods, named conditions, result columns (standard library only).

A condition is a name → (what it varies, :class:`studies.cell.CellConfig` overrides); every row
records the figures the cell really used (:data:`CONDITION_FIELDS`).
"""
from __future__ import annotations

ALL_METHODS = ("paper", "paper-lsq", "traditional", "joint-rigid", "joint")

# name → (what it varies, CellConfig overrides). The default cell is docs/spec.md §7: yaw 1°, pitch
# 0.25°, roll 0.2°, touch σ 0.25 mm, pixel σ 0.3 px, 25 targets / 55 touches on gauge blocks
# 0–150 mm, mm-level Delta errors, encoder scale within ±1 % of nominal.
CONDITIONS: dict[str, tuple[str, dict]] = {
    "default": ("docs/spec.md §7 cell", {}),
    "yaw0": ("belt yaw", {"belt_yaw_deg": 0.0}),
    "yaw3": ("belt yaw", {"belt_yaw_deg": 3.0}),
    "tilt0": ("belt tilt", {"belt_pitch_deg": 0.0, "belt_roll_deg": 0.0}),
    "tilt1": ("belt tilt", {"belt_pitch_deg": 1.0, "belt_roll_deg": 0.8}),
    "touch0.1": ("pendant noise", {"touch_noise_mm": 0.1}),
    "touch0.5": ("pendant noise", {"touch_noise_mm": 0.5}),
    "pixel0.1": ("camera noise", {"pixel_noise_px": 0.1}),
    "pixel1.0": ("camera noise", {"pixel_noise_px": 1.0}),
    "touches30": ("touches", {"n_targets": 14, "n_touches": 30}),
    "touches75": ("touches", {"n_targets": 34, "n_touches": 75}),
    "heights0": ("heights", {"touch_heights_mm": (0.0,)}),
    "delta0": ("Delta error", {"delta_error_scale": 0.0}),
    "delta2": ("Delta error", {"delta_error_scale": 2.0}),
    "encoder0": ("encoder scale error", {"encoder_scale_spread": 0.0}),
    "encoder5": ("encoder scale error", {"encoder_scale_spread": 0.05}),
}
# the CellConfig figures written on every row (the values the cell really used)
CONDITION_FIELDS = ("belt_yaw_deg", "belt_pitch_deg", "belt_roll_deg", "touch_noise_mm",
                    "pixel_noise_px", "n_targets", "n_touches", "touch_heights_mm",
                    "delta_error_scale", "encoder_scale_spread")
# held-out error by robot-frame x of the target at the grasp (position along the belt in the
# workspace; the belt runs ≈ along robot x). Default workspace: x ≈ −750…+800 mm; the two
# outer bins also take the few targets beyond the outer edges.
X_BIN_EDGES_MM = tuple(float(x) for x in range(-800, 801, 200))
N_BINS = len(X_BIN_EDGES_MM) - 1
BIN_COLUMNS = tuple(f"{kind}_x{k}" for k in range(N_BINS) for kind in ("bin_n", "bin_mean",
                                                                       "bin_rms"))
COLUMNS = (("condition", "group", "seed", "method", "ok", "reason")
           + CONDITION_FIELDS
           + ("n_heldout", "n_missing", "mean_mm", "p95_mm", "max_mm", "rms_mm", "fit_s",
              "eval_s", "cell_s", "coverage_u95", "mean_u95_mm", "crb_rms_mm",
              "travel_min_mm", "travel_max_mm")
           + BIN_COLUMNS + ("worker_pid",))


def _parse_names(text: str | None, known, what: str, option: str) -> list[str]:
    """``"a,b"`` → names checked against ``known``; ``"all"`` or None → all of them."""
    from calib.errors import InputError
    if text is None or text.strip() == "all":
        return list(known)
    names = [t.strip() for t in text.split(",")]
    if not all(names):           # ',' ran no cell and then read a results file never written
        raise InputError(f"an empty {what} name in {text!r} (names separated by single commas)",
                         field=option)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise InputError(f"unknown {what}(s) {', '.join(unknown)}; known: {', '.join(known)}",
                         field=option)
    return list(dict.fromkeys(names))           # a name given twice runs once


def parse_conditions(text: str | None, option: str = "--conditions") -> list[str]:
    """``"default,yaw3"`` → names; ``"all"`` or None → every condition."""
    return _parse_names(text, list(CONDITIONS), "condition", option)


def parse_methods(text: str | None) -> list[str]:
    return _parse_names(text, list(ALL_METHODS), "method", "--methods")


def cell_config(condition: str, seed: int):
    from studies.cell import CellConfig
    return CellConfig(seed=int(seed), **CONDITIONS[condition][1])


def fmt_value(v):
    """A figure as written on a row: tuples as ``a|b|c``."""
    if isinstance(v, (tuple, list)):
        return "|".join(f"{float(x):g}" for x in v)
    return v
