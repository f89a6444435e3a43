"""Pictures and videos of a plant: a top-down PNG (matplotlib) and a mission video (PyBullet).

``draw_world`` needs only matplotlib; ``VideoRecorder`` renders a PyBullet client off-screen with
the eglRenderer plugin when it loads, TinyRenderer otherwise, and writes H.264 with a HUD of the
mission (``hud``); see docs/rendering.md.
"""

from __future__ import annotations

from amarl_sim.render.hud import HudState, RobotState, mission_state
from amarl_sim.render.topdown import draw_world
from amarl_sim.render.video import Renderer, VideoRecorder, View

__all__ = [
    "HudState",
    "Renderer",
    "RobotState",
    "VideoRecorder",
    "View",
    "draw_world",
    "mission_state",
]
