"""One-call set-up of a plant: world, fleet and option paths, validated, ready to simulate."""

from __future__ import annotations

from dataclasses import dataclass

from amarl_sim import assets
from amarl_sim.fleet import Fleet, load_robot_types, make_fleet
from amarl_sim.planning.options import OptionPaths, PlannerSettings, plan_options_for
from amarl_sim.world import World, load_world


@dataclass(frozen=True)
class Plant:
    """A world, a fleet, and each robot type's planned option paths."""

    world: World
    fleet: Fleet
    option_paths: dict[str, OptionPaths]


def load_plant(
    world: str, fleet: str, fleet_file: str | None = None, planner: PlannerSettings | None = None,
    progress: bool = True,
) -> Plant:
    """Load and validate a world (bundled name or file) and a fleet, and plan their options.

    Args:
        world: ``C``, ``A``, ``B`` or a path to a world file.
        fleet: robot types in order, e.g. ``runner,runner,scutum``.
        fleet_file: the fleet file defining the types (default: the bundled one).
        planner: planning settings.
        progress: a progress bar on stderr while paths are planned; planned paths are cached
            (see ``planning.options.cache_dir``), so it shows only on a cold start (Map B's
            two types, planned at the same time: about a minute on 2 cores).
    """
    w = load_world(assets.world_path(world))
    types_file = assets.fleet_file_path(fleet_file)
    f = make_fleet(fleet, load_robot_types(types_file), str(types_file))
    radii = {t.name: t.footprint_radius_m for t in f.types}
    return Plant(w, f, plan_options_for(w, radii, planner, progress=progress))
