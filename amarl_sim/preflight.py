"""What the command line checks before a command starts any work.

Each command's inputs (world, fleet, routes, numbers, output paths) are validated here in
milliseconds, before any planning, calibration, rendering or worker process starts; the
runs check their own folders and allocation files (``experiments.checks``) as early.
"""

from __future__ import annotations

import argparse

from amarl_sim import assets
from amarl_sim.errors import ConfigError
from amarl_sim.fleet import Fleet, load_robot_types, make_fleet
from amarl_sim.outpaths import check_output_dir, check_output_file
from amarl_sim.world import World, load_world

#: Picture formats ``amarl show --out`` can write.
PICTURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def _plant(args: argparse.Namespace) -> tuple[World, Fleet]:
    world = load_world(assets.world_path(args.world), check_reachability=False)
    types_file = assets.fleet_file_path(args.fleet_file)
    return world, make_fleet(args.fleet, load_robot_types(types_file), str(types_file))


def _at_least(option: str, value: int, lo: int) -> None:
    if value < lo:
        raise ConfigError(option, str(value), f"must be >= {lo}")


def check_args(args: argparse.Namespace) -> list[str]:
    """Validate a parsed command line; returns the warnings of a world file it names.

    Raises:
        ConfigError: the first input at fault, named.
    """
    cmd = args.command
    world = None
    if cmd in ("show", "rollout", "synth", "train"):
        world, fleet = _plant(args)
    if cmd == "show":
        check_output_file(args.out, "--out", PICTURE_SUFFIXES)
    elif cmd == "rollout":
        from amarl_sim.experiments.rollout import parse_routes

        _at_least("--seed", args.seed, 0)
        parse_routes(args.route or [], fleet.robot_ids, tuple(world.locations))
        if args.video:
            check_output_file(args.video, "--video", (".mp4",))
    elif cmd == "synth":
        _at_least("--validate", args.validate, 0)
        _at_least("--calibration-rollouts", args.calibration_rollouts, 1)
        check_output_dir(args.out or f"runs/synth_{world.name.lower()}")
    elif cmd == "train":
        _at_least("--seed", args.seed, 0)
        _at_least("--episodes", args.episodes, 1)
        if args.out:
            check_output_dir(args.out)
    elif cmd == "reproduce":
        world = load_world(assets.world_path(args.world), check_reachability=False)
        _at_least("--episodes", args.episodes, 1)
        if args.out:
            check_output_dir(args.out)
    elif cmd == "demo":
        from amarl_sim.experiments.reproduce import ReproduceConfig

        check_output_dir(args.out)
        if args.episodes > 0:
            ReproduceConfig(world="C", seeds=args.seeds, episodes=args.episodes,
                            workers=args.workers)  # fmt: skip
    bundled = (getattr(args, "world", "") or "").upper() in assets.WORLDS
    # The bundled worlds' warnings are by design and documented (docs/worlds.md, Warnings).
    return [] if world is None or bundled else list(world.warnings)
