"""Named, typed signals exchanged between drivers, controller, safety and logging.

All quantities in SI units. Index i = f (front), r (rear) axle bridge; j = r (right),
l (left) wheel, as in the paper. Times ``t`` are seconds on the loop's monotonic clock.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class LaserMeasurement:
    """Laser readings of both axle bridges.

    y_f, y_r: lateral displacement of the bridge centre P from the track centreline [m].
    psi_f, psi_r: yaw angle of the bridge [rad].
    """

    y_f: float
    psi_f: float
    y_r: float
    psi_r: float


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """Control torques per axle bridge [N m].

    The right wheel gets +tau_i and the left wheel -tau_i (paper, section 2): the two
    motors of a bridge act equal in amount and opposite in direction.
    """

    tau_f: float
    tau_r: float


@dataclass(frozen=True, slots=True)
class LateralReference:
    """Desired lateral displacement per axle bridge [m]."""

    y_ref_f: float
    y_ref_r: float


ZERO_TORQUE = TorqueCommand(0.0, 0.0)
ZERO_REFERENCE = LateralReference(0.0, 0.0)
