"""A pick, in the two forms robot controllers take, and the picks file (docs/spec.md §10).

A :class:`Pick` is what the runtime sends for one lump. It carries the target twice:

* **form A — belt coordinates with an encoder latch** (``belt_mm`` at ``encoder_grasp``): for a
  controller that tracks the conveyor itself (its own encoder input, as the paper's controller
  does). The lump's belt position at any later reading E is ``belt_mm + f·Δ(E, encoder_grasp)·x̂``
  (docs/spec.md §1); the controller follows it with its own encoder, so a belt that slows, stops
  or reverses after dispatch does not matter.
* **form B — the compensated nominal command at the planned intercept** (``command.cmd_mm``,
  robot frame, at ``t_grasp_s``): for a point-to-point controller that only moves to a point.
  ``cmd = FK_nominal(IK_calibrated(target))`` (docs/spec.md §2) of the lump's predicted position
  at the intercept; it is right only if the belt moves as predicted between dispatch and grasp.

Times are on the stream's monotonic clock (the frames' ``t_s``), seconds.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from runtime.safety import SafeCommand

PICK_COLUMNS = ("pick", "robot", "target", "t_dispatch_s", "t_grasp_s", "encoder_grasp",
                "x_belt", "y_belt", "height", "cmd_x", "cmd_y", "cmd_z", "class", "outcome")
OUTCOMES = ("success", "miss", "cancelled")


@dataclass(frozen=True)
class Pick:
    """One lump to grasp.

    ``target``: the tracker's target id (the TARGETS.csv id); ``robot``: 0 = most upstream;
    ``t_dispatch_s``: when it was (or is to be) sent; ``t_grasp_s``: the planned grasp instant;
    ``encoder_grasp``: the raw reading predicted at the grasp; ``belt_mm``: (x, y, height) of the
    lump's top centre in belt coordinates at ``encoder_grasp`` (form A with the latch
    ``encoder_grasp``); ``command``: the safe command at the intercept (form B, robot frame of
    this robot); ``cls``: class code; ``joints_deg``: the calibrated joints at the intercept.
    """

    target: int
    robot: int
    t_dispatch_s: float
    t_grasp_s: float
    encoder_grasp: int
    belt_mm: tuple
    command: SafeCommand
    cls: int = -1
    joints_deg: tuple = ()

    @property
    def t_s(self) -> float:
        """Seconds from dispatch to the grasp."""
        return self.t_grasp_s - self.t_dispatch_s

    @property
    def x_belt_mm(self) -> float:
        return self.belt_mm[0]

    @property
    def y_belt_mm(self) -> float:
        return self.belt_mm[1]

    def with_robot(self, robot: int) -> Pick:
        return replace(self, robot=int(robot))


def pick_row(number: int, pick: Pick, outcome: str, class_names=()) -> str:
    """One CSV line of the picks file (no newline)."""
    if outcome not in OUTCOMES:
        raise ValueError(f"outcome must be one of {OUTCOMES}")
    x, y, h = pick.belt_mm
    cx, cy, cz = pick.command.cmd_mm
    name = class_names[pick.cls] if 0 <= pick.cls < len(class_names) else ""
    return (f"{number},{pick.robot},{pick.target},{pick.t_dispatch_s:.4f},{pick.t_grasp_s:.4f},"
            f"{pick.encoder_grasp},{x:.3f},{y:.3f},{h:.2f},{cx:.3f},{cy:.3f},{cz:.3f},{name},{outcome}")


def write_picks(path, picks, class_names=()) -> None:
    """Write a picks file atomically: ``picks`` = (Pick, outcome) in dispatch order; rows are
    numbered 0, 1, … in that order (docs/spec.md §10)."""
    from calib.atomic import write_text_atomic
    lines = [",".join(PICK_COLUMNS)]
    lines += [pick_row(i, p, outcome, class_names) for i, (p, outcome) in enumerate(picks)]
    write_text_atomic(path, "\n".join(lines) + "\n")
