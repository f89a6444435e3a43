"""``amarl rollout``: drive fixed routes in the physics, all robots at once, optionally on video."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from amarl_sim.util.errors import ConfigError

if TYPE_CHECKING:
    from amarl_sim.plant import PlantFiles


def parse_routes(
    items: Sequence[str], robot_ids: Sequence[str], targets: Sequence[str]
) -> dict[str, list[str]]:
    """Routes from ``ROBOT=T1,T2,...`` strings (the CLI's ``--route``), checked against the
    fleet's robot ids and the world's targets.

    Raises:
        ConfigError: an item that is not ``ROBOT=T1,...``, an unknown robot or target.
    """
    routes: dict[str, list[str]] = {}
    for item in items:
        rid, sep, rest = item.partition("=")
        if not sep or not rest:
            raise ConfigError(
                "--route", item, "expected ROBOT=T1,T2,...", "e.g. robot_0=p1,p2,depot"
            )
        if rid not in robot_ids:
            raise ConfigError(
                "--route", item, f"unknown robot {rid!r}", f"use {', '.join(robot_ids)}"
            )
        if rid in routes:
            raise ConfigError("--route", item, f"a second route for {rid}",
                              "give each robot one --route")
        stops = [s.strip() for s in rest.split(",")]
        for s in stops:
            if s not in targets:
                raise ConfigError(
                    "--route", item, f"unknown target {s!r}", f"use {', '.join(targets)}"
                )
        routes[rid] = stops
    return routes


def rollout(
    world: str | PlantFiles,
    fleet: str | None,
    routes: Mapping[str, Sequence[str]] | Sequence[str],
    seed: int = 0,
    video: str | None = None,
    fleet_file: str | None = None,
    *,
    view: str = "overview",
    progress: bool = True,
    noise: bool = True,
) -> dict:
    """Drive each robot along its route in the physics; returns the rollout report.

    Args:
        world: ``C``, ``A``, ``B`` or a world file; or the world and fleet as
            ``plant.read_plant_files`` read them (then ``fleet`` is None).
        fleet: robot types in order, e.g. ``runner,runner``.
        routes: targets per robot id (``{"robot_0": ["p1", "depot"]}``) or the CLI's
            ``["robot_0=p1,depot", ...]``.
        seed: physics noise seed.
        video: write an H.264 video with the mission's HUD to this file (``.mp4``).
        fleet_file: the fleet file defining the types (default: the bundled one).
        view: the video's camera panels: ``overview``, ``topdown`` or ``both``.
        progress: report cold path planning on stderr.
        noise: the plant's disturbances (docs/physics.md, "Noise"); ``False``: the
            deterministic plant, the same whatever the seed.

    Returns:
        The report of ``amarl rollout --json`` (see the README); with a video also
        ``video_renderer`` (``egl`` or ``tiny``).

    Raises:
        ConfigError: a bad world, fleet or route.
    """
    from amarl_sim.plant import load_plant
    from amarl_sim.sim.mission import run_routes

    if video:  # the renderers and the encoder only when there is a video to make
        from amarl_sim.render.video import VideoRecorder, View

        if view not in tuple(View):
            raise ConfigError("rollout", "view", f"unknown view {view!r}",
                              f"use one of: {', '.join(View)}")
    plant = load_plant(world, fleet, fleet_file, progress=progress)
    ids, targets = plant.fleet.robot_ids, tuple(plant.world.locations)
    if isinstance(routes, Mapping):
        routes = parse_routes([f"{rid}={','.join(stops)}" for rid, stops in routes.items()],
                              ids, targets)
    else:
        routes = parse_routes(list(routes), ids, targets)
    if not video:
        return run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=seed,
                          noise=noise)

    def factory(client: int) -> VideoRecorder:
        return VideoRecorder(client, plant.world, video, view=view)

    return run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=seed,
                      recorder_factory=factory, noise=noise)
