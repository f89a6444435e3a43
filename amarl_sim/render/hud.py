"""The heads-up display of a mission video: time, each robot's battery, dose and option, and the
team's risk against the map's bound.

:func:`mission_state` takes a snapshot of a running mission (``amarl_sim.sim.mission.MissionSim``,
read through its public attributes only); :func:`draw_hud` draws a snapshot into a strip of a
frame. Both are plain numpy and OpenCV: no pybullet.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from amarl_sim.render.topdown import TRAJECTORY_COLOURS

#: Robot colours (BGR), one per robot in fleet order: the top-down picture's trajectory
#: colours, so that a video and ``amarl show`` draw robot_0 alike.
ROBOT_BGR = tuple((int(c[5:7], 16), int(c[3:5], 16), int(c[1:3], 16)) for c in TRAJECTORY_COLOURS)
HUD_BG = (34, 32, 30)
TEXT = (235, 235, 235)
DIM = (150, 150, 150)
GREEN = (80, 190, 70)
AMBER = (0, 170, 250)
RED = (40, 40, 225)
BAR_BG = (70, 68, 66)
#: The team-risk bar spans this multiple of the bound, so that a breach shows as a longer bar.
RISK_BAR_SPAN = 1.5
#: Risk above this fraction of the bound draws the bar amber (red only above the bound).
RISK_WARN_FRACTION = 0.8
#: Battery within this many points above the map's minimum draws amber.
BATTERY_WARN_PCT = 10.0
#: The HUD needs this many pixels across; narrower videos are padded to it.
HUD_MIN_WIDTH = 640
HEADER_H = 30
ROW_H = 22
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class RobotState:
    """One robot at one instant.

    Args:
        robot_id: e.g. ``robot_0``.
        robot_type: e.g. ``runner``.
        battery_pct: battery left (% of capacity).
        risk: dose as a fraction of the robot's damage dose.
        phase: ``idle``, ``travel``, ``inspect`` or ``failed``.
        target: the current option's target, or ``None`` when idle.
        location: where the last option ended (a patrol point or the depot).
        xy: position (m).
        yaw: heading (rad).
        failure: why the robot failed, when it has.
    """

    robot_id: str
    robot_type: str
    battery_pct: float
    risk: float
    phase: str
    target: str | None
    location: str
    xy: tuple[float, float]
    yaw: float = 0.0
    failure: str = ""

    @property
    def doing(self) -> str:
        """The current option in words (``-> p4``, ``inspecting p4``, ``at depot``)."""
        if self.phase == "failed":
            return f"FAILED: {self.failure or 'failed'}"
        if self.phase == "travel":
            return f"-> {self.target}"
        if self.phase == "inspect":
            return "waiting at depot" if self.target == "depot" else f"inspecting {self.target}"
        return f"at {self.location}"


@dataclass(frozen=True)
class HudState:
    """What the HUD shows at one instant.

    Args:
        time_s: simulated time (s).
        robots: the robots in fleet order.
        max_risk: the map's bound on the team's total risk.
        min_battery_pct: the map's battery minimum (%).
        world: the world's name.
    """

    time_s: float
    robots: tuple[RobotState, ...]
    max_risk: float
    min_battery_pct: float
    world: str = ""

    @property
    def team_risk(self) -> float:
        return sum(r.risk for r in self.robots)


def mission_state(mission: Any) -> HudState:
    """A snapshot of a running ``MissionSim``: its time, and each robot's battery, dose, phase,
    target and pose (read from the physics; reading changes nothing)."""
    robots = []
    for rid, rtype in zip(mission.fleet.robot_ids, mission.fleet.types, strict=True):
        r = mission.robots[rid]
        x, y, yaw = mission.sim.pose(rid)
        robots.append(RobotState(
            rid, rtype.name, float(r.battery.left_pct), float(r.dose.risk), str(r.phase),
            r.target, str(r.location), (float(x), float(y)), float(yaw),
            str(getattr(r, "failure", "") or ""),
        ))
    m = mission.world.mission
    return HudState(float(mission.time_s), tuple(robots), float(m.max_risk),
                    float(m.min_battery_pct), mission.world.name)


def hud_height(robots: int, extra_rows: int = 0) -> int:
    """Height (px) of the HUD strip for this many robots (even, for the video encoder)."""
    h = HEADER_H + ROW_H * (robots + extra_rows) + 8
    return h + h % 2


def risk_colour(risk: float, bound: float) -> tuple[int, int, int]:
    """BGR of the team-risk bar: green, amber from 80 % of the bound, red above it."""
    if risk > bound:
        return RED
    return AMBER if risk > RISK_WARN_FRACTION * bound else GREEN


def battery_colour(left_pct: float, min_pct: float) -> tuple[int, int, int]:
    """BGR of a battery bar: green, amber within 10 points of the minimum, red below it."""
    if left_pct < min_pct:
        return RED
    return AMBER if left_pct < min_pct + BATTERY_WARN_PCT else GREEN


def text(img: np.ndarray, s: str, org: tuple[int, int], colour=TEXT, scale: float = 0.45,
         thickness: int = 1) -> int:
    """Write ``s`` with its baseline's left end at ``org``; returns the text's width (px)."""
    cv2.putText(img, s, org, FONT, scale, colour, thickness, cv2.LINE_AA)
    return cv2.getTextSize(s, FONT, scale, thickness)[0][0]


def _bar(img, x0: int, y0: int, w: int, h: int, fraction: float, colour, tick: float | None):
    cv2.rectangle(img, (x0, y0), (x0 + w - 1, y0 + h - 1), BAR_BG, -1)
    fill = int(round(max(0.0, min(1.0, fraction)) * w))
    if fill > 0:
        cv2.rectangle(img, (x0, y0), (x0 + fill - 1, y0 + h - 1), colour, -1)
    if tick is not None:
        tx = x0 + int(round(tick * w))
        cv2.line(img, (tx, y0 - 3), (tx, y0 + h + 2), TEXT, 1)
    return (x0, y0, x0 + w, y0 + h)


def draw_hud(strip: np.ndarray, state: HudState | None, caption: str | None = None,
             legend: np.ndarray | None = None) -> dict[str, tuple[int, int, int, int]]:
    """Draw the HUD into ``strip`` (BGR, at least :data:`HUD_MIN_WIDTH` wide), in place.

    Args:
        strip: the HUD's part of the frame, ``hud_height`` rows.
        state: the mission at this instant; ``None`` draws the caption alone.
        caption: text after the time in the header.
        legend: a small BGR image (the dose-rate scale) put at the right of the header, or in
            a row of its own below the robots when the header has no room for it.

    Returns:
        Where things were drawn, ``(x0, y0, x1, y1)`` in strip pixels: ``team_risk_bar`` and
        ``battery_bar:<robot>`` (each bar's full extent), ``legend``.
    """
    strip[:] = HUD_BG
    rects: dict[str, tuple[int, int, int, int]] = {}
    width = strip.shape[1]
    y = 20
    x = 8
    if state is not None:
        head = f"Map {state.world}" if state.world else ""
        if head:
            x += text(strip, head, (x, y), scale=0.5, thickness=1) + 14
        x += text(strip, f"t = {state.time_s:7.1f} s", (x, y), scale=0.5) + 18
        team = state.team_risk
        x += text(strip, "team risk", (x, y), DIM) + 8
        span = RISK_BAR_SPAN * state.max_risk
        rects["team_risk_bar"] = _bar(strip, x, y - 11, 150, 12, team / span,
                                      risk_colour(team, state.max_risk), 1 / RISK_BAR_SPAN)
        x += 150 + 8
        over = team > state.max_risk
        x += text(strip, f"{team:.4f} / bound {state.max_risk:g}", (x, y),
                  RED if over else TEXT) + 8
        if over:
            x += text(strip, "OVER", (x, y), RED, thickness=2) + 8
    if caption:
        x += text(strip, caption, (x, y), DIM) + 8
    row_y = HEADER_H
    if state is not None:
        for k, r in enumerate(state.robots):
            base = row_y + ROW_H * k + 15
            colour = ROBOT_BGR[k % len(ROBOT_BGR)]
            cv2.circle(strip, (14, base - 4), 6, colour, -1, cv2.LINE_AA)
            cv2.circle(strip, (14, base - 4), 7, TEXT, 1, cv2.LINE_AA)  # dark colours show too
            text(strip, f"{r.robot_id}", (26, base))
            text(strip, r.robot_type, (96, base), DIM)
            text(strip, "battery", (158, base), DIM)
            rects[f"battery_bar:{r.robot_id}"] = _bar(
                strip, 214, base - 10, 90, 11, r.battery_pct / 100.0,
                battery_colour(r.battery_pct, state.min_battery_pct),
                state.min_battery_pct / 100.0,
            )
            text(strip, f"{r.battery_pct:5.1f} %", (310, base))
            text(strip, f"risk {r.risk:.4f}", (376, base), DIM)
            text(strip, r.doing, (454, base), RED if r.phase == "failed" else TEXT)
        row_y += ROW_H * len(state.robots)
    if legend is not None:
        lh, lw = legend.shape[:2]
        if x + lw + 8 <= width:
            x0, y0 = width - lw - 8, max(2, (HEADER_H - lh) // 2)
        else:
            x0, y0 = 8, row_y + 2
        if y0 + lh <= strip.shape[0] and x0 + lw <= width:
            strip[y0 : y0 + lh, x0 : x0 + lw] = legend
            rects["legend"] = (x0, y0, x0 + lw, y0 + lh)
    return rects
