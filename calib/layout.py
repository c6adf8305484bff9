"""The default cell layout (docs/spec.md §7), in one place for the product and the studies.

:class:`Layout` is the cell as assumed before any fit: where the belt surface lies under the
robot, how wide it is, where the camera hangs, the encoder's nominal scale, and the gauge
blocks targets are put on. The commissioning design (:mod:`calib.commission.design`) starts
from it; the virtual cell (``studies.cell.CellConfig``) takes its defaults from it, so the two
cannot drift apart. A session may override any figure with an optional ``layout`` object.

Units: mm; robot frame for ``belt_z_mm`` and ``belt_center_y_mm``, belt frame otherwise.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

from calib.errors import InputError

log = logging.getLogger(__name__)

GAUGE_BLOCKS_MM = (0.0, 50.0, 100.0, 150.0)     # heights of the gauge blocks a target sits on
DEFAULT_TOLERANCE_MM = 0.6     # commissioning is done when the worst 95 % bound is within this (§11)
LINE_TOLERANCE_MM = 2.0        # a calibration fit for the line: uncertainty's GO, calibrate's check (§5)
MAX_LAYOUT_MM = 1e5            # no cell is 100 m across
MAX_MM_PER_COUNT = 100.0       # an encoder count of more than 10 cm measures nothing
DEFAULT_SIGHTINGS = 3          # sightings per target the advice asks for, spread over the view (§11)


@dataclass(frozen=True)
class Layout:
    """The cell as assumed before a fit, and the area the map must cover (docs/spec.md §7)."""

    belt_z_mm: float = -890.0
    belt_center_y_mm: float = 200.0
    belt_width_mm: float = 500.0
    edge_margin_mm: float = 50.0
    camera_upstream_mm: float = 1500.0
    camera_height_mm: float = 900.0
    encoder_mm_per_count: float = 0.05

    @classmethod
    def from_session(cls, session) -> "Layout":
        """Defaults, overridden by the session's optional ``layout`` object (same names)."""
        doc = (session.raw or {}).get("layout")
        if doc is None:
            return cls()
        if not isinstance(doc, dict):
            raise InputError("expected an object", source=session.source, field="layout")
        from calib.number_text import is_finite_json_number
        from calib.session import short_repr     # here: `sortcal --help` loads no numpy
        values = {}
        for key, value in doc.items():
            if key not in cls.__dataclass_fields__:
                continue          # unknown keys are kept and ignored, like the session's
            if not is_finite_json_number(value):
                raise InputError(f"expected a finite number, got {short_repr(value)}",
                                 source=session.source, field=f"layout.{key}")
            values[key] = float(value)
        out = cls(**values)
        for key, bad in out.problems().items():
            raise InputError(bad, source=session.source, field=f"layout.{key}")
        return out

    def problems(self) -> dict:
        """{key: why} for figures no cell has (docs/spec.md §1: the belt below the robot's
        base, the camera above the belt); empty when the layout is plausible."""
        out = {k: f"must be within ±{MAX_LAYOUT_MM:g} mm"
               for k in self.__dataclass_fields__ if abs(getattr(self, k)) > MAX_LAYOUT_MM}
        checks = {"belt_z_mm": (self.belt_z_mm < 0, "the belt lies below the robot's base: "
                                                    "must be < 0 mm (robot z is up)"),
                  "camera_height_mm": (self.camera_height_mm > 0, "the camera hangs above the "
                                                                  "belt: must be > 0 mm"),
                  "edge_margin_mm": (self.edge_margin_mm >= 0, "must be ≥ 0 mm"),
                  "belt_width_mm": (self.belt_width_mm > 2 * self.edge_margin_mm,
                                    "must exceed twice edge_margin_mm"),
                  "encoder_mm_per_count": (0 < self.encoder_mm_per_count <= MAX_MM_PER_COUNT,
                                           f"must be in (0, {MAX_MM_PER_COUNT:g}] mm/count")}
        out.update({k: why for k, (ok, why) in checks.items() if not ok and k not in out})
        return out

    def y_range(self) -> tuple:
        half = self.belt_width_mm / 2 - self.edge_margin_mm
        return (self.belt_center_y_mm - half, self.belt_center_y_mm + half)


DEFAULT_LAYOUT = Layout()
