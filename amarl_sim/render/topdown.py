"""Top-down picture of a plant: walls, rooms, the dose-rate field, locations and paths.

Drawn with matplotlib's Agg canvas directly (no pyplot, no display, no global figure state), so
it is safe in worker processes and on machines without a screen.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib import colors as mcolors
from matplotlib import patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon
from matplotlib.path import Path as MplPath

from amarl_sim.geometry import Point
from amarl_sim.models.radiation import SECONDS_PER_HOUR, dose_rate_field
from amarl_sim.planning.options import OptionPaths
from amarl_sim.world import World

#: Colours of planned option paths, one per robot type in the order given (no reds: red
#: marks patrol points and the hot end of the heat map).
OPTION_COLOURS = ("#1f5fbf", "#2a9d3a", "#8a3ffc", "#0f9d9a", "#b8860b", "#555555")
#: Colours of executed trajectories, one per robot.
TRAJECTORY_COLOURS = ("#00b4d8", "#e056fd", "#3a5a40", "#ff8c00", "#6d597a", "#000000")
WALL_COLOUR = "#26262b"
PATROL_COLOUR = "#e01010"
DEPOT_COLOUR = "#1b3a8c"
HEAT_CMAP = "YlOrRd"
ROOM_FONT_PT = 9.0
#: Decades of dose rate shown below the hottest value before the colour scale saturates.
HEAT_DECADES = 4.0

#: Most heat-map cells along the plant's longer side: about the PNG's width in pixels.
MAX_HEAT_CELLS_PER_SIDE = 1600
_HALO = [patheffects.withStroke(linewidth=2.5, foreground="white", alpha=0.85)]


def draw_world(
    world: World,
    out_png: str | Path,
    option_paths: Mapping[str, OptionPaths] | None = None,
    trajectories: Mapping[str, Sequence[Point]] | None = None,
    dpi: int = 150,
    heat_resolution_m: float = 0.05,
) -> Path:
    """Draw ``world`` seen from above and write it to ``out_png``.

    Args:
        world: the plant.
        out_png: the PNG file to write (its folder is created).
        option_paths: planned option paths by robot type name; each is drawn as thin lines in
            one colour per type.
        trajectories: executed trajectories by robot id: (x, y) points in metres (further
            columns, such as a yaw, are ignored).
        dpi: resolution of the PNG; the figure is about 11 inches wide.
        heat_resolution_m: grid spacing of the dose-rate heat map; coarser on plants wider
            than ``MAX_HEAT_CELLS_PER_SIDE`` cells at this spacing.

    Returns:
        The path of the written PNG.
    """
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    x0, y0, x1, y1 = world.bounds
    width_m, height_m = x1 - x0, y1 - y0
    fig_w = 11.0
    fig_h = min(16.0, max(5.0, 0.78 * fig_w * height_m / width_m + 2.4))
    fig = Figure(figsize=(fig_w, fig_h), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_facecolor("white")

    handles: list = []
    _draw_heat_map(fig, ax, world, heat_resolution_m)
    map_w_in, map_h_in = 0.8 * fig_w, fig_h - 2.6
    _draw_rooms(ax, world, max(width_m / map_w_in, height_m / map_h_in))
    _draw_walls(ax, world)
    handles.append(Patch(facecolor=WALL_COLOUR, label="wall"))
    if option_paths:
        handles.extend(_draw_option_paths(ax, option_paths))
    if trajectories:
        handles.extend(_draw_trajectories(ax, trajectories))
    handles.extend(_draw_locations(ax, world))

    margin = 0.04 * max(width_m, height_m)
    ax.set_xlim(x0 - margin, x1 + margin)
    ax.set_ylim(y0 - margin, y1 + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, color="0.6", alpha=0.25, linewidth=0.5)
    ax.set_axisbelow(True)
    m = world.mission
    fig.suptitle(
        f"Map {world.name}:  risk bound {m.max_risk:g},  battery minimum {m.min_battery_pct:g} %",
        fontsize=13, fontweight="bold",
    )
    subtitle = f"{len(world.patrol_points)} patrol points, {m.visits_per_point} visits each"
    if world.description:
        subtitle = f"{world.description}  |  {m.visits_per_point} visits per point"
    ax.set_title(subtitle, fontsize=9.5, color="0.3")
    ax.legend(
        handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.1),
        ncol=min(len(handles), 4), fontsize=9, frameon=False, handlelength=2.4,
    )
    fig.savefig(out, dpi=dpi, facecolor="white")
    return out


def dose_rate_units(max_gy_per_h: float) -> tuple[str, float]:
    """The unit to show a field whose hottest value is ``max_gy_per_h``, and its factor."""
    return ("Gy/h", 1.0) if max_gy_per_h >= 1.0 else ("mGy/h", 1000.0)


def _draw_heat_map(fig: Figure, ax, world: World, resolution_m: float) -> None:
    if not world.sources:
        return
    x0, y0, x1, y1 = world.bounds
    # No finer than the picture's pixels: a large plant would need gigabytes at 5 cm.
    resolution_m = max(resolution_m, max(x1 - x0, y1 - y0) / MAX_HEAT_CELLS_PER_SIDE)
    nx = max(2, int(math.ceil((x1 - x0) / resolution_m)))
    ny = max(2, int(math.ceil((y1 - y0) / resolution_m)))
    xs = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
    ys = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
    xx, yy = np.meshgrid(xs, ys)
    rate = dose_rate_field(xx, yy, world.sources, shielding=1.0) * SECONDS_PER_HOUR
    inside = MplPath(world.outline).contains_points(np.column_stack([xx.ravel(), yy.ravel()]))
    inside = inside.reshape(xx.shape)
    vmax = float(rate[inside].max()) if inside.any() else float(rate.max())
    unit, factor = dose_rate_units(vmax)
    shown = np.ma.masked_where(~inside, rate * factor)
    vmax *= factor
    vmin = max(float(shown.min()), vmax * 10.0**-HEAT_DECADES)
    image = ax.imshow(
        shown, origin="lower", extent=(x0, x1, y0, y1), cmap=HEAT_CMAP, alpha=0.85,
        norm=mcolors.LogNorm(vmin=vmin, vmax=vmax), interpolation="bilinear", zorder=0,
    )
    # An inset colour bar is exactly as tall as the map, whatever the plant's aspect ratio.
    bar = fig.colorbar(image, cax=ax.inset_axes((1.015, 0.0, 0.022, 1.0)))
    bar.set_label(f"unshielded dose rate ({unit}, log scale)")


def _draw_rooms(ax, world: World, metres_per_inch: float) -> None:
    """Room names in a corner of each room, the corner farthest from markers and other names."""
    inset = 0.25 + world.wall_thickness_m / 2
    busy = [loc.at for loc in world.locations.values()] + [s.at for s in world.sources]
    char_m = 0.55 * ROOM_FONT_PT / 72.0 * metres_per_inch  # mean width of one character
    for room in world.rooms.values():
        rx0, ry0, rx1, ry1 = room.rect
        label = room.name.replace("_", " ")
        # Judge a corner by the middle of the label that would stand there.
        half = min(char_m * len(label) / 2, (rx1 - rx0) / 2 - inset)
        best = None
        for left in (True, False):
            for top in (True, False):
                x = rx0 + inset if left else rx1 - inset
                y = ry1 - inset if top else ry0 + inset
                mid = (x + half if left else x - half, y - char_m if top else y + char_m)
                score = min((math.dist(mid, b) for b in busy), default=math.inf)
                # Prefer the top-left corner when nothing is near any corner.
                score += 0.01 * (left + top)
                if best is None or score > best[0]:
                    best = (score, x, y, left, top)
        _, x, y, left, top = best
        busy.append((x + half if left else x - half, y - char_m if top else y + char_m))
        ax.text(
            x, y, label, ha="left" if left else "right", va="top" if top else "bottom",
            fontsize=ROOM_FONT_PT, color="0.42", style="italic", zorder=3, path_effects=_HALO,
        )


def _draw_walls(ax, world: World) -> None:
    for box in world.wall_boxes():
        ax.add_patch(
            Polygon(box.corners(), closed=True, facecolor=WALL_COLOUR, edgecolor="none", zorder=4)
        )


def _draw_option_paths(ax, option_paths: Mapping[str, OptionPaths]) -> list:
    handles = []
    for k, (rtype, paths) in enumerate(option_paths.items()):
        colour = OPTION_COLOURS[k % len(OPTION_COLOURS)]
        # Types of similar size plan nearly the same paths: dashes keep both visible.
        style = "-" if k % 2 == 0 else (0, (4, 2))
        drawn: set[frozenset[str]] = set()
        for (a, b), poly in paths.paths.items():
            pair = frozenset((a, b))
            if pair in drawn or len(poly) < 2:
                continue
            drawn.add(pair)
            pts = np.asarray(poly)
            ax.plot(pts[:, 0], pts[:, 1], color=colour, linestyle=style, linewidth=1.0,
                    alpha=0.85, zorder=5, solid_capstyle="round")
        handles.append(Line2D([], [], color=colour, linestyle=style, linewidth=1.4,
                              label=f"{rtype} options ({len(drawn)} paths)"))
    return handles


def _draw_trajectories(ax, trajectories: Mapping[str, Sequence[Point]]) -> list:
    handles = []
    for k, (robot, traj) in enumerate(trajectories.items()):
        if len(traj) == 0:
            continue
        colour = TRAJECTORY_COLOURS[k % len(TRAJECTORY_COLOURS)]
        pts = np.asarray(traj, dtype=float)
        if pts.ndim != 2 or pts.shape[1] < 2:
            raise ValueError(f"trajectories[{robot!r}]: expected (x, y) points, got {pts.shape}")
        pts = pts[:, :2]  # (x, y, yaw) poses work too
        ax.plot(pts[:, 0], pts[:, 1], color=colour, linewidth=1.8, alpha=0.9, zorder=6)
        ax.plot(*pts[-1], marker="o", markersize=6, color=colour, markeredgecolor="white",
                zorder=7)
        handles.append(Line2D([], [], color=colour, linewidth=1.8, marker="o", markersize=5,
                              markeredgecolor="white", label=f"{robot} (executed)"))
    return handles


def _label_offset(p: Point, world: World) -> tuple[float, float, str, str]:
    """Offset (points) and alignment that put a label on the side facing the plant's centre."""
    x0, y0, x1, y1 = world.bounds
    up = p[1] < (y0 + y1) / 2
    right = p[0] < x1 - 0.15 * (x1 - x0)
    dx, ha = (8.0, "left") if right else (-8.0, "right")
    dy, va = (6.0, "bottom") if up else (-6.0, "top")
    return dx, dy, ha, va


def _source_label_offset(p: Point, world: World) -> tuple[float, float, str, str]:
    """Like :func:`_label_offset`, but on the side where the label box covers least of the
    patrol points and their names and stays inside the plant (a source beside a patrol point
    hid its name on Map B)."""
    x0, y0, x1, y1 = world.bounds
    w, h = 0.16 * (x1 - x0), 0.08 * (y1 - y0)  # the two-line label, roughly, in metres
    gap = 0.01 * (x1 - x0)  # the label's offset from the source
    names = [(q.at[0] - 0.3, q.at[1] - 0.3, q.at[0] + 0.06 * (x1 - x0), q.at[1] + 0.05 * (y1 - y0))
             for q in world.patrol_points.values()]  # a point and its name, up-right of it

    def overlap(a: tuple[float, ...], b: tuple[float, ...]) -> float:
        return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))

    def cost(dx: float, dy: float) -> float:
        bx0 = p[0] + gap if dx > 0 else p[0] - gap - w
        by0 = p[1] + gap if dy > 0 else p[1] - gap - h
        box = (bx0, by0, bx0 + w, by0 + h)
        outside = w * h - overlap(box, (x0, y0, x1, y1))
        return sum(overlap(box, n) for n in names) + outside

    first = _label_offset(p, world)
    sides = [first] + [
        (dx, dy, "left" if dx > 0 else "right", "bottom" if dy > 0 else "top")
        for dx, dy in ((8.0, 6.0), (-8.0, 6.0), (8.0, -6.0), (-8.0, -6.0))
        if (dx, dy) != first[:2]
    ]
    return min(sides, key=lambda side: cost(side[0], side[1]))  # the first of equals


def _draw_locations(ax, world: World) -> list:
    for s in world.sources:
        ax.add_patch(Circle(s.at, s.radius_m, facecolor="black", edgecolor="white",
                            linewidth=1.0, zorder=8))
        dx, dy, ha, va = _source_label_offset(s.at, world)
        ax.annotate(
            f"{s.name}\n{s.strength_gy_per_h_at_1m:g} Gy/h at 1 m", s.at, xytext=(dx, dy),
            textcoords="offset points", ha=ha, va=va, fontsize=8, zorder=9,
            bbox={"boxstyle": "round,pad=0.25", "facecolor": "white", "alpha": 0.85,
                  "edgecolor": "0.3", "linewidth": 0.5},
        )
    for name, loc in world.patrol_points.items():
        ax.plot(*loc.at, marker="D", markersize=9, color=PATROL_COLOUR, markeredgecolor="white",
                markeredgewidth=1.2, linestyle="none", zorder=10)
        ax.annotate(name, loc.at, xytext=(7, 7), textcoords="offset points", fontsize=10,
                    fontweight="bold", color="#8b0000", zorder=11, path_effects=_HALO)
    d = world.depot.at
    ax.plot(*d, marker="s", markersize=11, color=DEPOT_COLOUR, markeredgecolor="white",
            markeredgewidth=1.2, linestyle="none", zorder=10)
    ax.annotate("depot", d, xytext=(9, -9), textcoords="offset points", fontsize=10,
                fontweight="bold", color=DEPOT_COLOUR, va="top", zorder=11,
                path_effects=_HALO)
    handles = [
        Line2D([], [], marker="D", color=PATROL_COLOUR, markeredgecolor="white", linestyle="none",
               markersize=8, label="patrol point"),
        Line2D([], [], marker="s", color=DEPOT_COLOUR, markeredgecolor="white", linestyle="none",
               markersize=9, label="depot"),
    ]
    if world.sources:
        handles.append(Line2D([], [], marker="o", color="black", markeredgecolor="white",
                              linestyle="none", markersize=9,
                              label="source (near-field radius)"))
    return handles
