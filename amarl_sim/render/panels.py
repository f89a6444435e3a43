"""The panels of a mission video and the frame's layout: what is drawn over the camera images,
and how the images and the HUD strip make one frame.

- :class:`PanelCamera`: one camera panel's matrices and size, where it sees a world point and
  where each of its pixels meets the floor;
- :func:`dose_map`: the top-down panel's floor colours (the dose rate, on the log scale of
  ``amarl show``) and the legend of that scale for the HUD;
- :class:`PanelPainter`: the patrol-point and depot names, the robots' tags and rings, and the
  robots' trails, drawn over a panel;
- :class:`FrameLayout`: the panels side by side above the HUD strip (:mod:`~amarl_sim.render.hud`),
  padded to the HUD's width and to even sizes (H.264 in yuv420p needs them).

Plain numpy, OpenCV and matplotlib's colour maps: no pybullet. The recorder
(:mod:`amarl_sim.render.video`) renders the camera images and writes the frames.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from matplotlib import colormaps
from matplotlib import colors as mcolors
from matplotlib.path import Path as MplPath

from amarl_sim.models.radiation import SECONDS_PER_HOUR, dose_rate_field
from amarl_sim.render.hud import HUD_BG, HUD_MIN_WIDTH, ROBOT_BGR, HudState, draw_hud, hud_height
from amarl_sim.render.topdown import HEAT_CMAP, HEAT_DECADES, dose_rate_units
from amarl_sim.world import World

#: Opacity of the dose-rate colours over the floor colour in the top-down panel.
HEAT_ALPHA = 0.85


@dataclass(frozen=True)
class PanelCamera:
    """One camera panel: pybullet's view and projection matrices (column-major, as
    ``computeViewMatrix`` and ``computeProjectionMatrixFOV`` give them) and its size in pixels."""

    view_matrix: Sequence[float]
    projection_matrix: Sequence[float]
    width: int
    height: int

    def project(self, x: float, y: float, z: float = 0.0) -> tuple[float, float]:
        """Pixel (column, row) where the camera sees the world point (x, y, z) in m."""
        view = np.asarray(self.view_matrix).reshape(4, 4).T  # pybullet matrices are column-major
        proj = np.asarray(self.projection_matrix).reshape(4, 4).T
        clip = proj @ view @ np.array([x, y, z, 1.0])
        ndc = clip[:3] / clip[3]
        return (ndc[0] + 1) / 2 * self.width, (1 - ndc[1]) / 2 * self.height

    def floor_points(self) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) in m where each pixel's centre meets the floor (z = 0)."""
        view = np.asarray(self.view_matrix).reshape(4, 4).T
        proj = np.asarray(self.projection_matrix).reshape(4, 4).T
        inv = np.linalg.inv(proj @ view)
        u = (np.arange(self.width) + 0.5) / self.width * 2 - 1
        v = 1 - (np.arange(self.height) + 0.5) / self.height * 2
        uu, vv = np.meshgrid(u, v)
        ends = []
        for depth in (-1.0, 1.0):  # the pixel's ray, from the near to the far plane
            clip = np.stack([uu, vv, np.full_like(uu, depth), np.ones_like(uu)], axis=-1)
            world = clip @ inv.T
            ends.append(world[..., :3] / world[..., 3:4])
        near, far = ends
        t = near[..., 2] / (near[..., 2] - far[..., 2])
        return near[..., 0] + t * (far[..., 0] - near[..., 0]), near[..., 1] + t * (
            far[..., 1] - near[..., 1]
        )


def dose_map(
    world: World, camera: PanelCamera, floor_rgba: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """The top-down panel's floor colours (BGR, the camera's size): the unshielded dose rate on
    the log scale of ``amarl show`` over ``floor_rgba``; and the colour scale's legend for the
    HUD (26 x 250 pixels, BGR)."""
    floor = np.empty((camera.height, camera.width, 3), np.uint8)
    floor[:] = [round(255 * c) for c in floor_rgba[2::-1]]
    legend = np.empty((26, 250, 3), np.uint8)
    legend[:] = HUD_BG
    if not world.sources:
        _put_text(legend, "no sources", (4, 17), (150, 150, 150), halo=False)
        return floor, legend
    xs, ys = camera.floor_points()
    rate = dose_rate_field(xs, ys, world.sources, shielding=1.0) * SECONDS_PER_HOUR
    inside = MplPath(world.outline).contains_points(np.column_stack([xs.ravel(), ys.ravel()]))
    vmax = float(rate.ravel()[inside].max()) if inside.any() else float(rate.max())
    vmin = max(float(rate.min()), vmax * 10.0**-HEAT_DECADES)
    norm = mcolors.LogNorm(vmin=vmin, vmax=vmax, clip=True)
    cmap = colormaps[HEAT_CMAP]
    heat = cmap(norm(rate))[..., 2::-1] * 255.0  # RGBA floats -> BGR
    floor[:] = np.rint(HEAT_ALPHA * heat + (1 - HEAT_ALPHA) * floor).astype(np.uint8)
    # The legend: the scale from vmin to vmax, left to right, with its end values.
    unit, factor = dose_rate_units(vmax)
    ramp = cmap(np.linspace(0.0, 1.0, 120))[:, 2::-1] * 255.0
    legend[4:12, 8:128] = np.rint(ramp).astype(np.uint8)[None, :, :]
    _put_text(legend, _number(vmin * factor), (8, 24), (200, 200, 200), 0.35, halo=False)
    hi = _number(vmax * factor)
    hi_w = cv2.getTextSize(hi, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)[0][0]
    _put_text(legend, hi, (128 - hi_w, 24), (200, 200, 200), 0.35, halo=False)
    _put_text(legend, f"dose rate {unit}", (134, 12), (200, 200, 200), 0.35, halo=False)
    _put_text(legend, "(log scale)", (134, 24), (150, 150, 150), 0.35, halo=False)
    return floor, legend


class PanelPainter:
    """Draws over the camera panels: the patrol-point and depot names, each robot's tag (and,
    from above, a ring round it), and the robots' trails in the top-down panel.

    Args:
        world: the plant (its patrol points and depot).
        cameras: the panels' cameras by panel name (``overview``, ``topdown``).
        label_z_m: height (m) of the patrol-point names: the top of their markers.
    """

    def __init__(
        self, world: World, cameras: Mapping[str, PanelCamera], label_z_m: float
    ) -> None:
        self.world = world
        self.cameras = cameras
        self.label_z_m = label_z_m
        self._trails: dict[str, list[tuple[int, int]]] = {}

    def project(
        self, x: float, y: float, z: float = 0.0, panel: str = "overview"
    ) -> tuple[float, float]:
        """Pixel (column, row) of ``panel`` (``overview`` or ``topdown``) where its camera sees
        the world point (x, y, z) in m, in that panel's own pixels."""
        return self.cameras["topdown" if panel == "topdown" else "overview"].project(x, y, z)

    def labels(self, frame: np.ndarray, panel: str = "overview") -> None:
        """The patrol points' and the depot's names."""
        top = self.label_z_m
        for name, loc in self.world.patrol_points.items():
            u, v = self.project(*loc.at, top, panel)
            _put_text(frame, name, (int(u) + 9, int(v) - 4), (0, 0, 150))
        u, v = self.project(*self.world.depot.at, 0.0, panel)
        # Left of the disc: robots leave the depot in every direction, labels stay readable;
        # right of it where the depot is at the frame's left edge.
        (text_w, _), _ = cv2.getTextSize("depot", cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        x = int(u) - 16 - text_w if int(u) - 16 - text_w >= 2 else int(u) + 16
        _put_text(frame, "depot", (x, int(v) + 5), (140, 50, 20))

    def robot_labels(self, frame: np.ndarray, state: HudState, panel: str) -> None:
        """Each robot's name beside it in its HUD colour on a dark tag (tags of robots side by
        side, as in the depot, are stacked, not overlapped); a ring round it from above."""
        placed: list[tuple[int, int, int, int]] = []
        h, w = frame.shape[:2]
        for k, r in enumerate(state.robots):
            colour = ROBOT_BGR[k % len(ROBOT_BGR)]
            u, v = self.project(*r.xy, 0.3, panel)
            if panel == "topdown":
                cv2.circle(frame, (int(u), int(v)), 9, (255, 255, 255), 4, cv2.LINE_AA)
                cv2.circle(frame, (int(u), int(v)), 9, colour, 2, cv2.LINE_AA)
            label = r.robot_id.removeprefix("robot_") if panel == "topdown" else r.robot_id
            (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
            x0 = min(max(0, int(u) + 8), w - tw - 6)
            y0 = min(max(0, int(v) + 4), h - th - 6)
            while any(x0 < b[2] and b[0] < x0 + tw + 6 and y0 < b[3] and b[1] < y0 + th + 6
                      for b in placed):
                y0 += th + 6
            box = (x0, y0, x0 + tw + 6, y0 + th + 6)
            placed.append(box)
            cv2.rectangle(frame, box[:2], (box[2] - 1, box[3] - 1), HUD_BG, -1)
            cv2.putText(frame, label, (x0 + 3, y0 + th + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        _light(colour), 1, cv2.LINE_AA)

    def trails(self, frame: np.ndarray, state: HudState) -> None:
        """Each robot's way so far, in the top-down panel (every frame extends it)."""
        for k, r in enumerate(state.robots):
            u, v = self.project(*r.xy, 0.0, "topdown")
            trail = self._trails.setdefault(r.robot_id, [])
            pixel = (int(round(u * 8)), int(round(v * 8)))  # 3 fractional bits: smooth lines
            if not trail or trail[-1] != pixel:
                trail.append(pixel)
            if len(trail) > 1:
                pts = np.asarray(trail, np.int32).reshape(-1, 1, 2)
                colour = ROBOT_BGR[k % len(ROBOT_BGR)]
                cv2.polylines(frame, [pts], False, colour, 2, cv2.LINE_AA, shift=3)


class FrameLayout:
    """Puts a frame together: the panels side by side, above the HUD strip.

    The HUD is laid out for the first frame's number of robots and keeps that layout (a video's
    frames all have one size). A frame narrower than the HUD is padded to
    :data:`~amarl_sim.render.hud.HUD_MIN_WIDTH`, and every frame to even sizes.

    Args:
        hud: draw the HUD strip; ``False``: the panels alone, the caption in the top-left corner.
        legend: the dose map's legend for the HUD (a top-down panel), or ``None``.
        name: what error messages name (the video file).
    """

    def __init__(self, hud: bool, legend: np.ndarray | None, name: str | Path | None) -> None:
        self.hud = hud
        self.legend = legend
        self.name = name
        #: Robot rows the HUD was laid out for (the first frame's), ``None`` before it.
        self.rows: int | None = None
        #: The HUD's areas in the last frame (name -> x0, y0, x1, y1 in its pixels).
        self.rects: dict[str, tuple[int, int, int, int]] = {}

    def compose(
        self, panels: list[np.ndarray], state: HudState | None, caption: str | None
    ) -> np.ndarray:
        """The frame (BGR): ``panels`` side by side above the HUD of ``state`` and ``caption``."""
        scene = np.hstack(panels)
        if not self.hud:
            if caption:
                _put_text(scene, caption, (8, 20), (20, 20, 20), scale=0.55)
            return _pad(
                scene, scene.shape[1] + scene.shape[1] % 2, scene.shape[0] + scene.shape[0] % 2
            )
        rows = len(state.robots) if state is not None else 0
        if self.rows is None:
            self.rows = rows
        elif rows != self.rows:
            raise ValueError(f"{self.name}: the HUD was laid out for {self.rows} "
                             f"robots, this frame has {rows}")
        width = max(scene.shape[1], HUD_MIN_WIDTH)
        width += width % 2
        legend = self.legend
        extra = 1 if legend is not None and width < 1000 else 0  # no room in the header
        strip = np.empty((hud_height(self.rows, extra), width, 3), np.uint8)
        rects = draw_hud(strip, state, caption, legend)
        top = _pad(scene, width, scene.shape[0] + scene.shape[0] % 2)
        self.rects = {k: (x0, y0 + top.shape[0], x1, y1 + top.shape[0])
                      for k, (x0, y0, x1, y1) in rects.items()}
        return np.vstack([top, strip])


def _put_text(frame: np.ndarray, text: str, org: tuple[int, int], colour, scale: float = 0.5,
              halo: bool = True) -> None:
    if halo:  # a white outline keeps labels readable over any floor
        cv2.putText(frame, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 3,
                    cv2.LINE_AA)
    cv2.putText(frame, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _number(value: float) -> str:
    """A dose rate for the legend: two significant digits, no exponent below a million."""
    return f"{value:,.0f}" if value >= 100 else f"{value:.2g}"


def _light(bgr: tuple[int, int, int]) -> tuple[int, int, int]:
    """A colour lifted towards white until it reads on the HUD's dark background."""
    lum = 0.114 * bgr[0] + 0.587 * bgr[1] + 0.299 * bgr[2]
    if lum >= 120:
        return bgr
    k = (120 - lum) / (255 - lum)
    return tuple(int(round(c + k * (255 - c))) for c in bgr)


def _pad(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """``img`` centred on a HUD-coloured canvas of ``width`` x ``height`` (at least its size)."""
    h, w = img.shape[:2]
    if (w, h) == (width, height):
        return img
    out = np.empty((height, width, 3), np.uint8)
    out[:] = HUD_BG
    x0 = (width - w) // 2
    out[:h, x0 : x0 + w] = img
    return out
