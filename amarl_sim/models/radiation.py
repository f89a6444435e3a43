"""Radiation dose: inverse-square dose rate from point sources, integrated along a trajectory.

Units: source strength in Gy/h at 1 m; dose rate in Gy/s; dose in Gy; risk is the dose as a
fraction of the robot's damage dose (1.0 = damaged). Walls are not modelled as attenuating.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

SECONDS_PER_HOUR = 3600.0


@dataclass(frozen=True)
class Source:
    """A radiation source (a world file's ``sources`` entry, :mod:`amarl_sim.world`).

    Args:
        name: identifier used in messages and pictures.
        at: position (m).
        strength_gy_per_h_at_1m: unshielded dose rate at 1 m, in gray per hour.
        radius_m: near-field radius; the inverse-square law is capped inside it.
    """

    name: str
    at: tuple[float, float]
    strength_gy_per_h_at_1m: float
    radius_m: float


def dose_rate_gy_per_s(
    x: float, y: float, sources: Sequence[Source], shielding: float = 1.0
) -> float:
    """Dose rate (Gy/s) at (x, y) behind a shield that passes ``shielding`` of it.

    Each source contributes ``S / max(d, radius)^2``: the inverse-square law, capped inside the
    source's near-field radius so that the rate stays finite at the source.
    """
    return _rate(x, y, rate_terms(sources), shielding)


def rate_terms(sources: Sequence[Source]) -> tuple[tuple[float, float, float, float], ...]:
    """Each source as (x m, y m, Gy/h at 1 m, near-field radius squared m^2): what
    :func:`dose_rate_gy_per_s` reads of it, taken out once for a meter's many samples."""
    return tuple(
        (s.at[0], s.at[1], s.strength_gy_per_h_at_1m, s.radius_m * s.radius_m) for s in sources
    )


def _rate(
    x: float, y: float, terms: tuple[tuple[float, float, float, float], ...], shielding: float
) -> float:
    total = 0.0
    for sx, sy, strength, r2 in terms:
        dx, dy = x - sx, y - sy
        d2 = dx * dx + dy * dy
        total += strength / (d2 if d2 > r2 else r2)
    return shielding * total / SECONDS_PER_HOUR


def dose_rate_field(
    xs: np.ndarray, ys: np.ndarray, sources: Sequence[Source], shielding: float = 1.0
) -> np.ndarray:
    """Vectorised :func:`dose_rate_gy_per_s` over arrays of coordinates."""
    total = np.zeros(np.broadcast(xs, ys).shape)
    for s in sources:
        d2 = (xs - s.at[0]) ** 2 + (ys - s.at[1]) ** 2
        total += s.strength_gy_per_h_at_1m / np.maximum(d2, s.radius_m**2)
    return shielding * total / SECONDS_PER_HOUR


@dataclass
class DoseMeter:
    """Accumulates one robot's dose by the trapezoid rule over its sampled trajectory.

    Args:
        sources: the world's sources.
        shielding: fraction of the dose rate that reaches the robot.
        damage_dose_gy: dose at which the robot counts as damaged.
    """

    sources: Sequence[Source]
    shielding: float
    damage_dose_gy: float
    dose_gy: float = 0.0
    _last_rate: float | None = None
    _terms_of: Sequence[Source] | None = field(default=None, repr=False, compare=False)
    _terms_cache: tuple = field(default=(), repr=False, compare=False)

    def _terms(self) -> tuple[tuple[float, float, float, float], ...]:
        """The sources' :func:`rate_terms`, read again only when ``sources`` is replaced (a
        runtime scenario does that): the meter samples them at every control tick."""
        if self._terms_of is not self.sources:
            self._terms_cache, self._terms_of = rate_terms(self.sources), self.sources
        return self._terms_cache

    def start(self, x: float, y: float) -> None:
        """Set the first sample of the trajectory."""
        self._last_rate = _rate(x, y, self._terms(), self.shielding)

    def advance(self, x: float, y: float, dt_s: float) -> float:
        """Move to (x, y) after ``dt_s`` seconds; returns the dose added (Gy)."""
        rate = _rate(x, y, self._terms(), self.shielding)
        last = rate if self._last_rate is None else self._last_rate
        added = 0.5 * (last + rate) * dt_s
        self.dose_gy += added
        self._last_rate = rate
        return added

    @property
    def risk(self) -> float:
        return self.dose_gy / self.damage_dose_gy

    @property
    def damaged(self) -> bool:
        return self.risk >= 1.0
