"""What the command line checks before a command starts any work.

Each command's inputs (world, fleet, routes, numbers, output paths) are validated here in
milliseconds, before any planning, calibration, rendering or worker process starts; the
runs check their own folders and allocation files (``experiments.checks``) as early. The world
and fleet are read here once (:class:`~amarl_sim.plant.PlantFiles`) and handed to the command.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from amarl_sim import assets
from amarl_sim.fleet import load_robot_types, make_fleet
from amarl_sim.plant import PlantFiles, read_plant_files
from amarl_sim.util.errors import ConfigError
from amarl_sim.util.outpaths import check_output_dir, check_output_file
from amarl_sim.world import load_world

if TYPE_CHECKING:
    from amarl_sim.experiments.reproduce import ReproduceConfig

#: Picture formats ``amarl show --out`` can write.
PICTURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Checked:
    """What :func:`check_args` found: the warnings of a world file it names, and the world and
    fleet it read (for the command to use, not to read again; ``None`` for a command that
    has none)."""

    warnings: list[str] = field(default_factory=list)
    files: PlantFiles | None = None


def _check_cluster(backend: str, address: str | None) -> None:
    """A Ray address that nothing answers at fails here, before planning and calibration."""
    if backend == "ray" and address:
        from amarl_sim.experiments.backends import check_ray_address

        check_ray_address(address)


def _at_least(option: str, value: int, lo: int) -> None:
    if value < lo:
        raise ConfigError(option, str(value), f"must be >= {lo}", f"give {option} {lo} or more")


def check_args(args: argparse.Namespace) -> Checked:
    """Validate a parsed command line; returns the warnings of a world file it names and the
    world and fleet it read.

    Raises:
        ConfigError: the first input at fault, named.
    """
    cmd = args.command
    world = files = None
    world_arg = getattr(args, "world", None)
    if cmd in ("show", "rollout", "synth", "train"):
        files = read_plant_files(args.world, args.fleet, args.fleet_file)
        world, fleet = files.world, files.fleet
    if cmd == "show":
        check_output_file(args.out, "--out", PICTURE_SUFFIXES)
    elif cmd == "rollout":
        from amarl_sim.experiments.rollout import parse_routes

        _at_least("--seed", args.seed, 0)
        parse_routes(args.route or [], fleet.robot_ids, tuple(world.locations))
        if args.video:
            check_output_file(args.video, "--video", (".mp4",))
    elif cmd == "synth":
        if not 0.5 <= args.confidence < 1.0:
            raise ConfigError("--confidence", str(args.confidence), "must be in [0.5, 1)",
                              "e.g. --confidence 0.95")
        _at_least("--validate", args.validate, 0)
        _at_least("--calibration-rollouts", args.calibration_rollouts, 1)
        if args.workers is not None:
            _at_least("--workers", args.workers, 1)  # left out: every core
        check_output_dir(args.out or f"runs/synth_{world.name.lower()}")
    elif cmd == "train":
        _at_least("--seed", args.seed, 0)
        _at_least("--episodes", args.episodes, 1)
        if not args.method.constrained and args.allocation:
            raise ConfigError("--allocation", args.allocation, "RL learns without an allocation, "
                              "so the file would be ignored", "leave out --allocation, or train "
                              "with --method amarl or amarl-shield")
        if args.out:
            check_output_dir(args.out)
    elif cmd == "reproduce":
        cfg = reproduce_config(args)
        world_arg = cfg.world
        try:
            world = load_world(assets.world_path(cfg.world), check_reachability=False)
        except ConfigError as exc:
            if args.config and args.world is None and exc.source == cfg.world:
                # The world named in the settings file: name the file too.
                raise ConfigError(args.config, "world", f"{cfg.world!r}: {exc.problem}",
                                  exc.fix) from None
            raise
        from amarl_sim.experiments.reproduce import grid_fleet

        types_file = assets.fleet_file_path(cfg.fleet_file)
        # A settings file's fleet: the file that names it is the one to fix.
        named_by = args.config if cfg.fleet and args.config else str(types_file)
        files = PlantFiles(world, make_fleet(grid_fleet(cfg), load_robot_types(types_file),
                                             named_by))
        if cfg.train_overrides.get("scenario"):
            # Before the sweep takes its folder (the lock): a bad scenario leaves nothing.
            from amarl_sim.runtime.scenarios import parse_scenario

            parse_scenario(cfg.train_overrides["scenario"], world, files.fleet, cfg.episodes)
        if cfg.out:
            given = not args.config or "out" in getattr(args, "given", ())
            check_output_dir(cfg.out, "--out" if given else f"{args.config}: out")
        _check_cluster(cfg.backend, cfg.address)
    elif cmd == "paper":
        from amarl_sim.experiments.backends import check_backend
        from amarl_sim.experiments.paper import PaperConfig

        check_output_dir(args.out)
        check_backend(args.backend, args.address)
        PaperConfig(maps=tuple(m.strip().upper() for m in args.maps.split(",") if m.strip()),
                    seeds=args.seeds, episodes=args.episodes, workers=args.workers,
                    methods=args.methods, backend=args.backend, address=args.address)
        _check_cluster(args.backend, args.address)
    elif cmd == "report":
        folder = Path(args.folder)
        if not folder.is_dir():
            raise ConfigError(str(folder), "(folder)",
                              "is a file, not a folder" if folder.exists() else "no such folder",
                              "give an amarl paper output folder, or published records such as "
                              "docs/results")
    elif cmd == "demo":
        from amarl_sim.experiments.reproduce import ReproduceConfig

        check_output_dir(args.out)
        _at_least("--episodes", args.episodes, 0)  # 0: no quick experiment
        if args.episodes > 0:
            ReproduceConfig(world="C", seeds=args.seeds, episodes=args.episodes,
                            workers=args.workers)
    bundled = (world_arg or "").upper() in assets.WORLDS
    # The bundled worlds' warnings are by design and documented (docs/worlds.md, Warnings).
    return Checked([] if world is None or bundled else list(world.warnings), files)


def reproduce_config(args: argparse.Namespace) -> ReproduceConfig:
    """The grid ``amarl reproduce`` runs: the ``--config`` file's settings with the flags given
    on the command line (and the world named there) in place of the file's fields; without
    ``--config``, the flags and their defaults.

    Raises:
        ConfigError: a bad settings file or flag, or no world named anywhere.
    """
    from amarl_sim.experiments.methods import Method
    from amarl_sim.experiments.reproduce import ReproduceConfig, read_config

    fields = read_config(args.config) if args.config else {}
    given = getattr(args, "given", ())
    flags = {
        "seeds": args.seeds,
        "episodes": args.episodes,
        "workers": args.workers,
        "learners": args.learners or (),
        "methods": args.methods,
        "out": args.out or "",
        "fleet": args.fleet or "",
        "fleet_file": args.fleet_file,
        "noise": args.noise,
        "encoding": args.encoding,
        "calibration_mode": getattr(args, "calibration_mode", "team"),
        "near_legs": getattr(args, "near_legs", 0),
        # Where the runs execute, never a setting of the grid's file: the records are the same.
        "backend": args.backend,
        "address": args.address,
    }
    fields |= {k: v for k, v in flags.items() if not args.config or k in given}
    if args.world is not None:
        fields["world"] = args.world
    runtime = {k: v for k in ("monitor", "scenario") if (v := getattr(args, k, None))}
    if runtime:  # the runtime monitor and the plant change go to every run
        fields["train_overrides"] = {**fields.get("train_overrides", {}), **runtime}
        if runtime.get("monitor") and Method.RL in fields.get("methods", ("rl",)):
            raise ConfigError("--monitor", "methods", "RL has no allocation to monitor",
                              "use --methods amarl,amarl-shield")
    if "world" not in fields:
        raise ConfigError(
            args.config or "amarl reproduce", "world", "no world given",
            f"name one ({', '.join(assets.WORLDS)} or a world file), or a world: in the --config file",
        )
    return ReproduceConfig(**fields)
