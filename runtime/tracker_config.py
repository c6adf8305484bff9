"""The belt tracker's settings, and the part of them a calibration can set."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

# the smallest gate the command line may widen to (touching 60 mm lumps): runtime/cli.py
GATE_MAX_MM = 28.0


@dataclass
class TrackerConfig:
    """Tracker settings (mm unless named otherwise)."""

    sigma_det_mm: float = 1.5          # one sighting's position σ (centroid + parallax)
    jitter_mm: float = 0.5             # σ of the belt position implied by one encoder latch
    scale_rel_sigma: float = 1e-3      # relative σ of the encoder scale (prediction drift)
    k_sigma: float = 4.0
    gate_min_mm: float = 20.0          # < half the smallest lump's diameter (60 mm lumps)
    gate_max_mm: float = GATE_MAX_MM         # never gate wider than this (touching 60 mm lumps)
    radius_abs_tol_mm: float = 15.0
    radius_rel_tol: float = 0.3
    height_abs_tol_mm: float = 15.0
    height_rel_tol: float = 0.3
    class_penalty: float = 4.0         # cost (in σ²) of a class mismatch (soft: classifiers flip)
    tentative_penalty: float = 4.0     # cost (in σ²) of joining a tentative track
    min_hits: int = 2
    tentative_max_misses: int = 2
    confirmed_max_misses: int = 14     # 2 s at 7 fps in view and not seen: the lump is gone
    weak_hits: int = 3                 # a lump with fewer hits than this and …
    weak_misses: int = 2               # … at least this many frames in view unseen is retracted
    suppress_frac: float = 0.9
    retire_downstream_mm: float = 300.0   # beyond the field's exit (covers short reversals)
    retire_upstream_mm: float = 3000.0
    park_mm: float = 3000.0            # confirmed tracks gone downstream are kept this much
    park_hysteresis_mm: float = 50.0   # longer: a reversal brings them back (0: never)
    edge_margin_mm: float = 5.0
    max_tracks: int = 4096
    n_classes: int = 8


def tracker_config_from_calibration(cal, **overrides) -> TrackerConfig:
    """A :class:`TrackerConfig` using what the calibration knows about its own uncertainty.

    Looked for: ``extra["runtime"]`` (keys of :class:`TrackerConfig`, e.g. ``sigma_det_mm``,
    ``gate_min_mm``), and the covariance entry of the encoder scale — ``encoder.scale`` of
    :mod:`calib.params` (relative: f ← f·(1 + s)) or a name containing ``encoder_scale``
    (absolute, mm/count) — whose σ, if larger, sets ``scale_rel_sigma`` (the prediction error
    grows with the travel since the last sighting). Anything absent keeps the default. The
    calibration's other uncertainties are common to all sightings of a lump and do not affect
    frame-to-frame association.
    """
    cfg = TrackerConfig()
    runtime = cal.extra.get("runtime") if isinstance(getattr(cal, "extra", None), dict) else None
    if isinstance(runtime, dict):
        for k, v in runtime.items():
            if hasattr(cfg, k) and isinstance(v, (int, float)) and np.isfinite(v):
                setattr(cfg, k, type(getattr(cfg, k))(v))
    cov = getattr(cal, "covariance", None)
    if cov is not None:
        try:
            names = list(cov["names"])
            M = np.asarray(cov["matrix"], dtype=float)
            for i, name in enumerate(names):
                if M[i, i] < 0:
                    continue
                if name == "encoder.scale":     # calib.params: relative already
                    cfg.scale_rel_sigma = max(cfg.scale_rel_sigma, float(np.sqrt(M[i, i])))
                elif "encoder_scale" in name:   # absolute σ of f (mm/count) → relative
                    sigma = float(np.sqrt(M[i, i])) / float(cal.encoder_scale_mm_per_count)
                    cfg.scale_rel_sigma = max(cfg.scale_rel_sigma, sigma)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            log.warning("calibration covariance not usable for the tracker (%s): default "
                        "encoder-scale uncertainty kept", exc)
    for k, v in overrides.items():
        setattr(cfg, k, v)
    return cfg
