"""One entry point for every calibration method, for demos and studies."""
from __future__ import annotations

from calib.calfile import Calibration
from calib.session import Session

METHODS = ("joint", "joint-rigid", "paper-lsq", "paper", "traditional")


def calibrate_method(session: Session, method: str, **options) -> Calibration:
    """Calibrate ``session`` with ``method`` (one of :data:`METHODS`)."""
    if method in ("paper", "paper-lsq", "traditional"):
        from calib.paper import calibrate_paper
        return calibrate_paper(session, method)
    if method in ("joint", "joint-rigid"):
        from calib.joint import calibrate_joint
        return calibrate_joint(session, with_delta=(method == "joint"), **options)
    raise ValueError(f"unknown method {method!r}")
