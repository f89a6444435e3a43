"""One-call set-up of a plant: world, fleet and option paths, validated, ready to simulate."""

from __future__ import annotations

from dataclasses import dataclass

from amarl_sim import assets
from amarl_sim.fleet import Fleet, load_robot_types, make_fleet
from amarl_sim.planning.options import (
    OptionPaths,
    PlannerSettings,
    plan_options_for,
    world_planner_settings,
)
from amarl_sim.world import NOMINAL_CLEARANCE_M, World, check_reachable, load_world


@dataclass(frozen=True)
class PlantFiles:
    """A world and a fleet as read from their files and checked, before anything is planned.

    A command reads them once (:func:`read_plant_files`), checks its other inputs against them
    in milliseconds, and hands them on to :func:`load_plant`.
    """

    world: World
    fleet: Fleet


def read_plant_files(world: str, fleet: str, fleet_file: str | None = None) -> PlantFiles:
    """Read and check a world (bundled name or file) and a fleet: every field, not yet the
    reachability of the points (:func:`load_plant` checks it before it plans).

    Args:
        world: ``C``, ``A``, ``B`` or a path to a world file.
        fleet: robot types in order, e.g. ``runner,runner,scutum``.
        fleet_file: the fleet file defining the types (default: the bundled one).

    Raises:
        ConfigError: naming the file, field or point at fault.
    """
    w = load_world(assets.world_path(world), check_reachability=False)
    world_planner_settings(w)  # a planner of no known name is refused now, not at planning
    types_file = assets.fleet_file_path(fleet_file)
    return PlantFiles(w, make_fleet(fleet, load_robot_types(types_file), str(types_file)))


@dataclass(frozen=True)
class Plant:
    """A world, a fleet, and each robot type's planned option paths."""

    world: World
    fleet: Fleet
    option_paths: dict[str, OptionPaths]


def load_plant(
    world: str | PlantFiles, fleet: str | None = None, fleet_file: str | None = None,
    planner: PlannerSettings | None = None, progress: bool = True,
) -> Plant:
    """Load and validate a world (bundled name or file) and a fleet, and plan their options.

    Args:
        world: ``C``, ``A``, ``B`` or a path to a world file; or the world and fleet as
            :func:`read_plant_files` read them (then ``fleet`` and ``fleet_file`` are not
            given, and the files are not read again).
        fleet: robot types in order, e.g. ``runner,runner,scutum``.
        fleet_file: the fleet file defining the types (default: the bundled one).
        planner: planning settings (default: those the world file names with ``planner:``,
            else OMPL's RRT-Connect; docs/worlds.md).
        progress: a progress bar on stderr while paths are planned; planned paths are cached
            (see ``planning.options.cache_dir``), so it shows only on a cold start (Map B's
            two types, planned at the same time: about a minute on 2 cores).
    """
    if isinstance(world, PlantFiles):
        if fleet is not None or fleet_file is not None:
            raise TypeError("load_plant: a PlantFiles carries its fleet; give no fleet with it")
        w, f = world.world, world.fleet
        check_reachable(w, NOMINAL_CLEARANCE_M)  # what load_world checks last, left till now
    else:
        if fleet is None:
            raise TypeError("load_plant: give the fleet, e.g. 'runner,runner'")
        files = read_plant_files(world, fleet, fleet_file)
        w, f = files.world, files.fleet
        check_reachable(w, NOMINAL_CLEARANCE_M)
    radii = {t.name: t.footprint_radius_m for t in f.types}
    return Plant(w, f, plan_options_for(w, radii, planner, progress=progress))
