"""Battery: electrical draw from wheel torque and speed, idle and inspection loads.

Units: power in W, energy in J, battery level in percent of capacity (100 = full).
Regenerative braking is not modelled: negative wheel power draws nothing and returns nothing.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass


def drive_power_w(
    torques_nm: Iterable[float], speeds_radps: Iterable[float], efficiency: float
) -> float:
    """Electrical power (W) the drive draws for the given wheel torques and speeds."""
    mech = 0.0
    for tau, omega in zip(torques_nm, speeds_radps, strict=True):
        p = tau * omega
        if p > 0.0:
            mech += p
    return mech / efficiency


def two_wheel_drive_power_w(
    left_nm: float, right_nm: float, left_radps: float, right_radps: float, efficiency: float
) -> float:
    """:func:`drive_power_w` of a robot's two wheels (the same float), without building the
    sequences: the mission calls it for every robot at every control tick."""
    mech = 0.0
    p = left_nm * left_radps
    if p > 0.0:
        mech += p
    p = right_nm * right_radps
    if p > 0.0:
        mech += p
    return mech / efficiency


def electrical_power_w(
    drive_w: float, idle_w: float, inspection_w: float, inspecting: bool
) -> float:
    """Total draw (W): drive, idle electronics, and the inspection payload while inspecting."""
    return drive_w + idle_w + (inspection_w if inspecting else 0.0)


@dataclass
class Battery:
    """One robot's battery. ``capacity_j`` is the usable energy."""

    capacity_j: float
    drawn_j: float = 0.0

    def draw(self, power_w: float, dt_s: float) -> None:
        self.drawn_j += power_w * dt_s

    @property
    def used_pct(self) -> float:
        return 100.0 * self.drawn_j / self.capacity_j

    @property
    def left_pct(self) -> float:
        return max(0.0, 100.0 - self.used_pct)

    @property
    def empty(self) -> bool:
        return self.drawn_j >= self.capacity_j
