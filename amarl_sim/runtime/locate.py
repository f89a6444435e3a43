"""Where the extra dose comes from: a point source fitted to a risk alarm's evidence.

A risk alarm says that some legs and inspections of a robot cost more dose than the table says
(``Alarm.evidence``: measured / mean ratios since the change point, the entries that did not
move among them). Scaling only the entries met since the change leaves every other entry at
its old figure, though a stronger valve or a new leak raises the dose of every path near it.
This module extrapolates with the plant's own dose model (``models.radiation``: inverse-square
from a point source, capped inside its near-field radius, walls not attenuating, the robot's
shielding; the model the dose meters integrate): the extra risk of entry ``i`` is
``s * g_i(x, y)``, ``g_i`` the risk of a unit source at ``(x, y)`` along the entry's path (at
the type's top speed, as the path model) or at its point (for the inspection time).

:meth:`DoseModel.locate` fits ``(x, y, s)`` by least squares (``s >= 0`` in closed form at
each position): first over candidate positions, a grid inside the outline and points along the
paths of the entries with the most extra dose, then continuously (Nelder-Mead on ``(x, y)``)
from the best of them. A path that passes close to a source gets most of its dose where it is
closest, so the fit's basin there is narrower than the grid's spacing: a position a third of a
metre off predicts such a leg a third too low or too high, and where two legs pass a source on
different sides no grid position fits both. On Map C's leak at (14, 6) the grid's best was 4 m
west, a source 4.7 times too strong, in 3 of the runtime benchmark's 5 runs (in one of them
the nearest 0.5 m grid positions predicted the two legs through the leak at 0.66 and 0.95, or
1.06 and 0.62, times their measured extra dose); with the path candidates and the continuous
fit the same alarms put it within 0.65 m of the leak in all 5, and Map B's, whose grid fit was
ambiguous in 2 of 5 runs, within 1 m in all 5 (docs/runtime_assurance.md;
``test_a_leak_between_two_legs_is_located_off_the_grid``). :meth:`DoseModel.extra_risk` gives
each entry's extra risk as **the largest over every candidate whose fit is within the noise of
the best** (its residual at most ``1 + tolerance`` times the best one's, plus a floor): a few
options seldom pin a source down, and where the evidence cannot tell two places apart the
table takes the worse. The fit is used only where it explains the evidence (``r2`` at least
``min_r2``); else adaptation keeps to the ratios.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from amarl_sim.geometry import point_in_polygon
from amarl_sim.models.radiation import SECONDS_PER_HOUR

#: The fitted source's near-field radius, m (the bundled valves' and the leak scenario's).
SOURCE_RADIUS_M = 0.5
#: Spacing of the candidate positions, m.
GRID_M = 0.5
#: The continuous fit starts from this many of the best candidate positions.
REFINE_STARTS = 12
#: Candidates are also taken along the paths of this many entries, those with the most
#: extra dose, every ``GRID_M``.
PATH_STARTS = 3
#: Sample spacing along a path, m.
STEP_M = 0.1
#: Entries of evidence a fit needs: a point source has three parameters (x, y, strength), so
#: two entries fit a curve of sources exactly, and the worst of them within the noise makes
#: every entry near that curve dire (Map B's moved source: the run stopped, no safe
#: allocation). With fewer, adaptation keeps to the ratios of the entries met.
MIN_ENTRIES = 3


@dataclass(frozen=True)
class Located:
    """The best point source and the candidates the evidence cannot tell from it."""

    x: float
    y: float
    strength_gy_per_h_at_1m: float
    r2: float
    candidates: int
    #: (x, y, strength) of every candidate within the noise of the best.
    near: tuple[tuple[float, float, float], ...]

    def describe(self) -> dict[str, Any]:
        return {"at": [round(self.x, 2), round(self.y, 2)],
                "strength_gy_per_h_at_1m": round(self.strength_gy_per_h_at_1m, 2),
                "r2": round(self.r2, 4), "candidates_within_noise": len(self.near),
                "of": self.candidates}


class DoseModel:
    """Unit-source risks of every leg and inspection of a plant's robot types.

    Args:
        plant: world, fleet and option paths (the paths the robots drive now).
        aliases: table type name -> the fleet type it copies (adaptation's own types, e.g.
            ``runner_robot_0``), so that their entries use that type's paths and shielding.
    """

    def __init__(self, plant: Any, aliases: Mapping[str, str] | None = None) -> None:
        self.world = plant.world
        self.aliases = dict(aliases or {})
        self._samples: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for rtype in {t.name: t for t in plant.fleet.types}.values():
            scale = rtype.shielding_factor / SECONDS_PER_HOUR / rtype.damage_dose_gy
            paths = plant.option_paths[rtype.name]
            for (a, b), path in paths.paths.items():
                xs, ys, w = [], [], []
                for p, q in zip(path, path[1:], strict=False):
                    seg = math.dist(p, q)
                    n = max(1, math.ceil(seg / STEP_M))
                    t = (np.arange(n) + 0.5) / n
                    xs.append(p[0] + t * (q[0] - p[0]))
                    ys.append(p[1] + t * (q[1] - p[1]))
                    w.append(np.full(n, seg / n / rtype.max_speed_mps * scale))
                if xs:
                    self._samples[(rtype.name, a, b)] = (np.concatenate(xs), np.concatenate(ys),
                                                         np.concatenate(w))
            dwell = self.world.mission.inspection_s * scale
            for name, loc in self.world.patrol_points.items():
                self._samples[(rtype.name, name)] = (np.array([loc.at[0]]), np.array([loc.at[1]]),
                                                     np.array([dwell]))
        x0, y0, x1, y1 = self.world.bounds
        grid = [(x, y) for x in np.arange(x0 + GRID_M / 2, x1, GRID_M)
                for y in np.arange(y0 + GRID_M / 2, y1, GRID_M)
                if point_in_polygon(float(x), float(y), self.world.outline)]
        self.cx = np.array([g[0] for g in grid])
        self.cy = np.array([g[1] for g in grid])

    def _base(self, key: tuple[str, ...]) -> tuple[str, ...]:
        return (self.aliases.get(key[0], key[0]), *key[1:])

    def known(self, key: tuple[str, ...]) -> bool:
        return self._base(key) in self._samples

    def unit(self, key: tuple[str, ...], cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
        """Risk of the entry from a 1 Gy/h-at-1-m source at each candidate position."""
        xs, ys, w = self._samples[self._base(key)]
        d2 = (xs[None, :] - cx[:, None]) ** 2 + (ys[None, :] - cy[:, None]) ** 2
        return (w[None, :] / np.maximum(d2, SOURCE_RADIUS_M**2)).sum(axis=1)

    def locate(self, excess: Mapping[tuple[str, ...], float], tolerance: float = 0.5,
               floor: float = 1e-8, min_r2: float = 0.5) -> Located | None:
        """The point source that best explains each entry's extra risk (``excess``: measured
        minus the table's mean, averaged over its options); ``None`` when none explains it,
        or when fewer than :data:`MIN_ENTRIES` entries are known to the model."""
        keys = [k for k in excess if self.known(k)]
        if len(keys) < MIN_ENTRIES:
            return None
        e = np.array([excess[k] for k in keys])
        total = float(e @ e)
        if total <= 0 or e.max() <= 0:
            return None
        # Candidates: the grid, and the points along the paths of the entries with the most
        # extra dose (a source near a path is where its dose peaks, in a basin narrower than
        # the grid's spacing).
        px, py = self._along(sorted(keys, key=lambda k: -excess[k])[:PATH_STARTS])
        cx, cy = np.concatenate([self.cx, px]), np.concatenate([self.cy, py])
        resid, s = self._fit(keys, e, cx, cy)
        cx, cy, resid, s = [*cx], [*cy], [*resid], [*s]
        for i in np.argsort(resid)[:REFINE_STARTS]:
            x, y, r, strength = self._refine(keys, e, total, float(cx[i]), float(cy[i]))
            cx.append(x)
            cy.append(y)
            resid.append(r)
            s.append(strength)
        cx, cy, resid, s = (np.array(v) for v in (cx, cy, resid, s))
        best = int(np.argmin(resid))
        r2 = 1.0 - float(resid[best]) / total
        if r2 < min_r2 or s[best] <= 0:
            return None
        near = np.flatnonzero(resid <= resid[best] * (1.0 + tolerance) + floor * len(keys))
        return Located(float(cx[best]), float(cy[best]), float(s[best]), r2, len(cx),
                       tuple((float(cx[i]), float(cy[i]), float(s[i])) for i in near))

    def _fit(self, keys: list, e: np.ndarray, cx: np.ndarray,
             cy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(residual, strength) of the best-fitting source at each candidate position."""
        g = np.stack([self.unit(k, cx, cy) for k in keys], axis=1)  # candidates x keys
        gg = (g * g).sum(axis=1)
        s = np.maximum(0.0, (g @ e) / np.maximum(gg, 1e-300))
        return ((e[None, :] - s[:, None] * g) ** 2).sum(axis=1), s

    def _along(self, keys: list) -> tuple[np.ndarray, np.ndarray]:
        """Points every ``GRID_M`` along the entries' paths (an inspection: its point), inside
        the outline."""
        xs, ys = [], []
        for key in keys:
            px, py, _ = self._samples[self._base(key)]
            every = max(1, round(GRID_M / STEP_M))
            for x, y in zip(px[::every], py[::every], strict=True):
                if point_in_polygon(float(x), float(y), self.world.outline):
                    xs.append(float(x))
                    ys.append(float(y))
        return np.array(xs), np.array(ys)

    def _refine(self, keys: list, e: np.ndarray, total: float, x0: float,
                y0: float) -> tuple[float, float, float, float]:
        """The continuous fit from a grid position: (x, y, residual, strength)."""
        from scipy.optimize import minimize

        def objective(p: np.ndarray) -> float:
            if not point_in_polygon(float(p[0]), float(p[1]), self.world.outline):
                return 1e9
            return float(self._fit(keys, e, p[:1], p[1:])[0][0]) / total

        step = GRID_M / 2
        simplex = [[x0, y0], [x0 + step, y0], [x0, y0 + step]]
        res = minimize(objective, np.array([x0, y0]), method="Nelder-Mead",
                       options={"xatol": 0.01, "fatol": 1e-9, "maxiter": 300,
                                "initial_simplex": simplex})
        x, y = float(res.x[0]), float(res.x[1])
        if not point_in_polygon(x, y, self.world.outline):
            x, y = x0, y0
        r, s = self._fit(keys, e, np.array([x]), np.array([y]))
        return x, y, float(r[0]), float(s[0])

    def extra_risk(self, located: Located, keys: list[tuple[str, ...]]) -> dict[tuple, float]:
        """Each entry's extra risk: the largest any candidate within the noise would cause."""
        near = np.array(located.near)
        out = {}
        for key in keys:
            if self.known(key):
                out[key] = float((near[:, 2] * self.unit(key, near[:, 0], near[:, 1])).max())
        return out
