"""The default cell layout (docs/spec.md §7), in one place for the product and the studies.

:class:`Layout` is the cell as assumed before any fit: where the belt surface lies under the
robot, how wide it is, where the camera hangs, the encoder's nominal scale, and the gauge
blocks targets are put on. The commissioning design (:mod:`calib.commission.design`) starts
from it; the virtual cell (``studies.cell.CellConfig``) takes its defaults from it, so the two
cannot drift apart. A session may override any figure with an optional ``layout`` object.

The belt's centre line passes through the robot-frame point (0, ``belt_center_y_mm``,
``belt_z_mm``) along the travel, which is robot x turned by ``belt_yaw_deg`` about robot z
(90: along robot y; 180: backwards along x); ``belt_pitch_deg`` and ``belt_roll_deg`` tilt it
(:func:`kinematics.belt.belt_rotation`). The camera hangs ``camera_upstream_mm`` upstream of that
point along the travel and ``camera_height_mm`` above the belt, looking down with image u along
the travel, turned by ``camera_roll_deg`` about its view axis
(:func:`kinematics.belt.camera_looking_down`). Across the belt, the area is given in any belt
frame (the layout's own or a fit's) by :meth:`Layout.y_range`.

Units: mm and deg; robot frame for ``belt_z_mm`` and ``belt_center_y_mm``, belt frame otherwise.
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
MAX_TILT_DEG = 30.0            # a belt pitched or rolled more than this is no conveyor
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
    belt_yaw_deg: float = 0.0
    belt_pitch_deg: float = 0.0
    belt_roll_deg: float = 0.0
    camera_roll_deg: float = 0.0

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
        checks.update({k: (abs(getattr(self, k)) <= MAX_TILT_DEG,
                           f"must be within ±{MAX_TILT_DEG:g} deg (a belt, not a slide)")
                       for k in ("belt_pitch_deg", "belt_roll_deg")})
        checks.update({k: (abs(getattr(self, k)) <= 360.0, "must be within ±360 deg")
                       for k in ("belt_yaw_deg", "camera_roll_deg")})
        out.update({k: why for k, (ok, why) in checks.items() if not ok and k not in out})
        return out

    def belt_to_robot(self):
        """4×4: the belt frame the layout says (docs/spec.md §1 convention)."""
        from kinematics.belt import belt_frame, belt_rotation
        R = belt_rotation(self.belt_yaw_deg, self.belt_pitch_deg, self.belt_roll_deg)
        return belt_frame(R[:, 0], R[:, 2], [0.0, self.belt_center_y_mm, self.belt_z_mm])

    def centre_in(self, belt_to_robot=None):
        """(x, y) belt coordinates of the belt's centre point (0, ``belt_center_y_mm``,
        ``belt_z_mm``) in the belt frame ``belt_to_robot`` (default: the layout's own)."""
        import numpy as np
        H = np.asarray(self.belt_to_robot() if belt_to_robot is None else belt_to_robot, float)
        p = (np.array([0.0, self.belt_center_y_mm, self.belt_z_mm]) - H[:3, 3]) @ H[:3, :3]
        return float(p[0]), float(p[1])

    def belt_edges(self, belt_to_robot=None) -> tuple:
        """(lo, hi) belt y of the belt's edges in the frame ``belt_to_robot``."""
        y = self.centre_in(belt_to_robot)[1]
        return (y - self.belt_width_mm / 2, y + self.belt_width_mm / 2)

    def y_range(self, belt_to_robot=None) -> tuple:
        """(lo, hi) belt y where targets go (the edges less ``edge_margin_mm``) in the frame
        ``belt_to_robot`` (default: the layout's own; a fit's belt frame may put y = 0 elsewhere
        and, for a belt running backwards, turn y over)."""
        lo, hi = self.belt_edges(belt_to_robot)
        return (lo + self.edge_margin_mm, hi - self.edge_margin_mm)


DEFAULT_LAYOUT = Layout()
