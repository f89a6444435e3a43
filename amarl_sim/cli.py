"""The ``amarl`` command line. It only parses arguments and calls the library."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from amarl_sim.synthesis.allocation import InfeasibleError
from amarl_sim.util.errors import BackendError, ConfigError

if TYPE_CHECKING:
    from amarl_sim.plant import PlantFiles

#: Exit codes of ``amarl`` (the README lists them).
EXIT_OK = 0
EXIT_FAILED = 1  # a rollout, demo or played mission that did not succeed
EXIT_BAD_INPUT = 2  # a bad world, fleet, route or argument (argparse uses 2 as well)
EXIT_NO_SAFE_POLICY = 3  # no policy meets the map's limits (synth, or AMARL's synthesis)
EXIT_ERROR = 4  # anything else: an unexpected error, printed with its traceback
# Interrupts (amarl_sim.util.interrupts): 130 Ctrl-C, 143 SIGTERM, 141 a closed pipe.

#: The entry-point group of plugins: each entry names a function (or a module) that registers
#: learners (``learners.register_learner``), scenarios (``runtime.scenarios.register_scenario``),
#: selection rules or encodings; ``amarl`` loads them before it reads its arguments, so that
#: ``--learner`` and the rest offer what they add. In a plugin's ``pyproject.toml``:
#: ``[project.entry-points."amarl_sim.plugins"] my_learner = "my_package.amarl:register"``.
PLUGIN_GROUP = "amarl_sim.plugins"

DEFAULT_DEMO_ROUTES = {
    "robot_0": ["p1", "p4", "p1", "p4", "p1", "p4", "depot"],
    "robot_1": ["p2", "p3", "p2", "p3", "p2", "p3", "depot"],
}


def cmd_worlds(args: argparse.Namespace) -> int:
    from amarl_sim import assets
    from amarl_sim.world import load_world, world_summary

    rows = [world_summary(load_world(assets.world_path(n))) for n in assets.WORLDS]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    head = f"{'world':6} {'size (m)':>11} {'rooms':>5} {'points':>6} {'sources':>7} {'doors':>5} {'max risk':>8} {'min batt %':>10}"
    print(head)
    for r in rows:
        size = f"{r['size_m'][0]:g} x {r['size_m'][1]:g}"
        print(
            f"{r['name']:6} {size:>11} {r['rooms']:>5} {r['patrol_points']:>6} {r['sources']:>7} "
            f"{len(r['doors']):>5} {r['max_risk']:>8g} {r['min_battery_pct']:>10g}"
        )
    print("(--json: each world's interior doors, the centres door-blocked scenarios name)")
    return 0


def _plant_files(args: argparse.Namespace, files: PlantFiles | None) -> PlantFiles:
    """The world and fleet preflight read (``files``), or, for a caller that gives none, those
    of ``args`` read now."""
    from amarl_sim.plant import read_plant_files

    return files or read_plant_files(args.world, args.fleet, args.fleet_file)


def cmd_show(args: argparse.Namespace, files: PlantFiles | None = None) -> int:
    from amarl_sim.plant import load_plant
    from amarl_sim.render.topdown import draw_world

    plant = load_plant(_plant_files(args, files))
    out = draw_world(plant.world, args.out, option_paths=plant.option_paths)
    print(f"wrote {out}")
    return 0


def cmd_rollout(args: argparse.Namespace, files: PlantFiles | None = None) -> int:
    from amarl_sim.experiments.rollout import rollout

    report = rollout(_plant_files(args, files), None, args.route or [], args.seed, args.video,
                     view=args.view, noise=args.noise)
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        _print_rollout(report)
    if args.video:
        print(
            f"video: {args.video} (rendered with {report.get('video_renderer')})", file=sys.stderr
        )
    return EXIT_OK if report["success"] else EXIT_FAILED


def _print_rollout(report: dict) -> None:
    print(f"world {report['world']}  fleet {report['fleet']}  seed {report['seed']}  "
          f"sim {report['sim_time_s']:.1f} s  wall {report['wall_time_s']:.2f} s  "
          f"steps {report['physics_steps']}")
    w = max(7, *(len(r["type"]) for r in report["robots"].values()))  # a type of one's own
    print(
        f"{'robot':8} {'type':{w}} {'ok':3} {'energy %':>8} {'left %':>7} {'risk':>8} {'dist m':>7} {'time s':>7}"
    )
    for rid, r in report["robots"].items():
        print(
            f"{rid:8} {r['type']:{w}} {'yes' if r['success'] else 'NO':3} {r['energy_used_pct']:8.2f} "
            f"{r['battery_left_pct']:7.2f} {r['risk']:8.4f} {r['distance_m']:7.2f} {r['sim_time_s']:7.1f}"
            + (f"  {r['failure']}" if r.get("failure") else "")  # why it failed
        )
    print(f"team risk {report['team_risk']:.4f}   robot contacts {report['robot_contacts']}")


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job on its built-in default: Map C's picture, a rollout with video and JSON,
    and a quick variant of ``reproduce C`` (every learner, RL and AMARL, few episodes)."""
    from amarl_sim.experiments.reproduce import ReproduceConfig, check_grid
    from amarl_sim.experiments.reproduce import run as reproduce
    from amarl_sim.experiments.rollout import rollout
    from amarl_sim.plant import load_plant, read_plant_files
    from amarl_sim.render.topdown import draw_world

    out = Path(args.out)
    grid = None
    files = read_plant_files("C", "runner,runner")  # the grid's too: Map C's paper fleet
    if args.episodes > 0:
        grid = ReproduceConfig(world="C", seeds=args.seeds, episodes=args.episodes,
                               workers=args.workers, out=str(out / "map_c"))
        check_grid(grid, files)  # before the picture and the rollout overwrite another run's
    out.mkdir(parents=True, exist_ok=True)
    plant = load_plant(files)
    picture = draw_world(plant.world, out / "map_c.png", option_paths=plant.option_paths)
    routes = [f"{rid}={','.join(stops)}" for rid, stops in DEFAULT_DEMO_ROUTES.items()]
    report = rollout(files, None, routes, seed=0, video=str(out / "rollout_c.mp4"),
                     view=args.view)
    (out / "rollout_c.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    _print_rollout(report)
    print(f"\npicture: {picture}\nvideo:   {out / 'rollout_c.mp4'} ({report.get('video_renderer')})"
          f"\nreport:  {out / 'rollout_c.json'}\n")
    if args.episodes > 0:
        print(f"quick experiment: map C, every learner as RL and AMARL, {args.seeds} seeds x "
              f"{args.episodes} episodes (the paper's is 5 x 200: amarl reproduce C)")
        res = reproduce(grid, files)
        print((res.out / "summary.md").read_text())
        print(f"figures: {', '.join(str(f) for f in res.figures)}\nruns:    {res.out}/runs/")
    return EXIT_OK if report["success"] else EXIT_FAILED


def _print_allocation(result) -> None:
    a = result.allocation
    if a is None:
        inf = result.infeasibility
        print(f"no safe policy: {inf.describe() if inf else 'infeasible'}")
        return
    w = max(7, *(len(r.robot_type) for r in a.robots))  # a type of one's own
    print(
        f"{'robot':8} {'type':{w}} {'points (visits)':28} {'energy %':>8} {'left %':>7} {'risk':>8}"
    )
    for r in a.robots:
        pts = " ".join(f"{p}({r.visits[p]})" for p in r.points) or "-"
        print(f"{r.robot_id:8} {r.robot_type:{w}} {pts:28} {r.completed_energy_pct:8.2f} "
              f"{r.battery_left_pct:7.2f} {r.completed_risk:8.4f}")
    print(f"team: energy {a.completed_team_energy_pct:.2f} %, risk {a.completed_team_risk:.4f} "
          f"(bound {a.max_risk:g}, margin {a.risk_margin:.4f}); battery minimum "
          f"{a.min_battery_pct:g} % (least margin {a.battery_margin_pct:.2f}); rule {a.rule}; "
          f"{result.states} states")
    if a.mask_team_risk is None:
        print("AMARL mask: no envelope (the table lacks a leg between a robot's points)")
    else:
        verdict = "within" if a.mask_within_bound else "ABOVE"
        print(f"AMARL mask: the worst route it allows (any order, home when none is open) has team "
              f"risk {a.mask_team_risk:.4f}, {verdict} the bound {a.max_risk:g}")
    if a.mask_team_risk is not None and a.requires_shield:
        print("AMARL mask: it does not keep every limit by itself; use --method amarl-shield")
    for note in a.triangle_violations[:3]:
        print(f"warning: {note}")
    if a.claim.get("sentence"):
        print(f"\nclaim: {a.claim['sentence']}")


def cmd_synth(args: argparse.Namespace, files: PlantFiles | None = None) -> int:
    from amarl_sim.abstraction.derive import SoloCalibrationSettings, TeamCalibrationSettings
    from amarl_sim.experiments.synth import synthesise_plant, validate_allocation
    from amarl_sim.plant import load_plant

    if args.near_legs and args.calibration != "targeted":  # before any planning
        raise ConfigError("amarl synth", "--near-legs", f"{args.near_legs} given with "
                          f"--calibration {args.calibration}: only the targeted calibration "
                          "drives a first pass of near legs", "add --calibration targeted, or "
                          "drop --near-legs")
    plant = load_plant(_plant_files(args, files))
    out = Path(args.out or f"runs/synth_{plant.world.name.lower()}")
    noise = args.noise
    if args.calibration == "solo":
        calibration = SoloCalibrationSettings(rollouts=args.calibration_rollouts, noise=noise)
    elif args.calibration == "targeted":
        calibration = TeamCalibrationSettings(
            confidence=args.confidence, noise=noise, mode="targeted",
            target_encoding=args.encoding, target_select=args.select, near_legs=args.near_legs,
        )
    else:
        calibration = TeamCalibrationSettings(confidence=args.confidence, noise=noise)
    result = synthesise_plant(
        plant, out, select=args.select, encoding=args.encoding, calibration=calibration,
        progress=not args.json, workers=args.workers,
    )
    validation = None
    if result.allocation is not None and args.validate:
        validation = validate_allocation(plant, result.allocation, args.validate, out)
    if args.json:
        doc = {"feasible": result.feasible, "out": str(out), "states": result.states,
               "allocation": result.allocation.to_dict() if result.allocation else None,
               "infeasibility": result.infeasibility.describe() if result.infeasibility else None,
               "validation": validation}
        print(json.dumps(doc, indent=2, sort_keys=True, default=str))
    else:
        _print_allocation(result)
        hint = fleet_hint(args.world, plant.fleet.spec)
        if not result.feasible and hint:
            print(hint)
        if validation:
            _print_validation(validation)
        print(f"\noutputs in {out}/")
    return EXIT_OK if result.feasible else EXIT_NO_SAFE_POLICY


def fleet_hint(world: str, fleet: str) -> str | None:
    """For a bundled map run with another fleet than its experiment's in the paper (or, for a
    map beyond the paper, than the one it is laid out for): which one that is (``--fleet``
    defaults to two Runners; Map B's experiment adds a Scutum, Map E is for six robots)."""
    from amarl_sim import assets
    from amarl_sim.experiments.paper_grid import PAPER_FLEETS

    paper = PAPER_FLEETS.get(world)  # a bundled map's name; a world file has no such fleet
    if paper is None:
        own = assets.WORLD_FLEETS.get(world)
        if own is None or own == fleet:
            return None
        return f"map {world} is laid out for the fleet {own}: --fleet {own}"
    if paper == fleet:
        return None
    return f"map {world}'s experiment in the paper has the fleet {paper}: --fleet {paper}"


def _print_validation(v: dict) -> None:
    print(f"\nphysics validation, {v['runs']} runs: team risk {v['team_risk']['mean']:.4f} "
          f"[{v['team_risk']['ci95'][0]:.4f}, {v['team_risk']['ci95'][1]:.4f}] "
          f"(predicted {v['team_risk']['predicted']:.4f}); success {v['success_rate']:.2f}")
    for rid, r in v["robots"].items():
        b = r["battery_left_pct"]
        print(f"  {rid}: battery left {b['mean']:.2f} [{b['ci95'][0]:.2f}, {b['ci95'][1]:.2f}] "
              f"(predicted {b['predicted']:.2f}), risk {r['risk']['mean']:.4f} "
              f"(predicted {r['risk']['predicted']:.4f})")


def cmd_train(args: argparse.Namespace, files: PlantFiles | None = None) -> int:
    from amarl_sim.experiments.train import TrainConfig, run

    cfg = TrainConfig(world=args.world, fleet=args.fleet, learner=args.learner, method=args.method,
                      episodes=args.episodes, seed=args.seed, out=args.out or "",
                      allocation_file=args.allocation, fleet_file=args.fleet_file,
                      noise=args.noise, monitor=args.monitor,
                      scenario=args.scenario, encoding=args.encoding,
                      learner_config=learner_settings(args.learner_set or ()))
    res = run(cfg, files)
    tail = min(50, res.episodes)
    print(f"{res.episodes} episodes; first success at episode {res.first_success}; success rate "
          f"over the last {tail} {res.success_rate_last_50:.2f}; risk violations "
          f"{res.risk_violations}\nrun folder: {res.out}/ (episodes.csv, options.csv, policy.json, "
          "risk.png, battery.png)")
    runtime = Path(res.out) / "runtime.json"
    if cfg.monitor and runtime.exists():
        rt = json.loads(runtime.read_text())
        alarms = rt.get("alarms", [])
        lost = sorted({f"{a['robot']} ({a['lost']})" for a in alarms if a.get("lost")})
        print(f"monitor: {len(alarms)} alarm(s) ({rt.get('false_alarms', 0)} before any plant "
              f"change), {rt.get('resyntheses', 0)} re-synthesis(es); legs flagged: "
              f"{', '.join(rt.get('legs_flagged', [])) or 'none'}"
              f"{'; robots lost: ' + ', '.join(lost) if lost else ''} (runtime.json, "
              "allocations.jsonl)")
    if res.outcome != "completed":
        print(f"stopped after {res.episodes} of {cfg.episodes} episodes: {res.outcome} (the team "
              f"stays in the dock; allocations.jsonl says why)")
        return EXIT_NO_SAFE_POLICY
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from amarl_sim.runtime.scenarios import scenarios_table

    print(scenarios_table(), end="")
    return 0


def _either(names: Iterable[str]) -> str:
    """``a, b or c``."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def _registered(what: str, names: Callable[[], Iterable[str]], make: Callable[[str], Any] = str):
    """An argparse ``type`` for one name of a registry, made ``make(name)``; the registry is
    read as the argument is parsed (a learner registered from outside counts), and a name it
    lacks is refused with the ones it has."""

    def parse(text: str) -> Any:
        known = list(names())
        if text not in known:
            raise argparse.ArgumentTypeError(f"unknown {what} {text!r}; use one of: "
                                             f"{', '.join(known)}")
        return make(text)

    return parse


def _registered_list(what: str, names: Callable[[], Iterable[str]],
                     make: Callable[[str], Any] = str):
    """As :func:`_registered`, for comma-separated names (a tuple; empty for an empty text)."""
    one = _registered(what, names, make)

    def parse(text: str) -> tuple[Any, ...]:
        return tuple(one(t.strip()) for t in text.split(",") if t.strip())

    return parse


def _on_off(text: str) -> bool:
    """``--noise``: ``on`` or ``off``, made a bool here, once."""
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from 'on', 'off')")
    return text == "on"


def _learners() -> list[str]:
    from amarl_sim.learners import LEARNERS

    return list(LEARNERS)


def _learner_extras() -> str:
    """What the registered learners that need an extra need, for ``--learner``'s help:
    ``; mappo, ippo, qmix: the [marl] extra``, or nothing."""
    from amarl_sim.learners import LEARNERS

    extras: dict[str, list[str]] = {}
    for name, entry in LEARNERS.items():
        if entry.extra:
            extras.setdefault(entry.extra, []).append(name)
    return "".join(f"; {', '.join(names)}: the [{extra}] extra"
                   for extra, names in extras.items())


def _methods() -> list[str]:
    from amarl_sim.experiments.methods import METHODS

    return list(METHODS)


def _method(text: str) -> Any:
    from amarl_sim.experiments.methods import Method

    return Method(text)


def learner_arg(s: argparse.ArgumentParser, flag: str = "--learner", **kwargs: Any) -> None:
    """``--learner`` (one name) or ``--learners`` (comma-separated): the registered learners."""
    many = flag.endswith("s")
    kwargs.setdefault("help", (f"comma-separated, of: {', '.join(_learners())}" if many
                               else _either(_learners())) + _learner_extras())
    kind = _registered_list if many else _registered
    s.add_argument(flag, type=kind("learner", _learners), metavar="{" + ",".join(_learners())
                   + "}" + (",..." if many else ""), **kwargs)


def learner_settings(pairs: Iterable[str]) -> dict[str, Any]:
    """``--learner-set FIELD=VALUE`` pairs as a learner's settings (each value read as a YAML
    scalar: ``2``, ``0.5``, ``true``); the learner's config checks the fields themselves.

    Raises:
        ConfigError: a pair without ``=``, an empty field, or a field given twice.
    """
    import yaml

    out: dict[str, Any] = {}
    for pair in pairs:
        field, eq, value = pair.partition("=")
        field = field.strip()
        if not eq or not field:
            raise ConfigError("train", "--learner-set", f"expected FIELD=VALUE, got {pair!r}",
                              "for example --learner-set plants=2")
        if field in out:
            raise ConfigError("train", "--learner-set", f"{field} given twice",
                              "give each field once")
        try:
            out[field] = yaml.safe_load(value) if value.strip() else value
        except yaml.YAMLError:
            out[field] = value
    return out


def method_arg(s: argparse.ArgumentParser, flag: str = "--method", **kwargs: Any) -> None:
    """``--method`` (one, a Method) or ``--methods`` (comma-separated): every method."""
    many = flag.endswith("s")
    kwargs.setdefault("help", (f"comma-separated, of: {', '.join(_methods())}" if many
                               else _either(_methods())) + " (amarl-shield: AMARL with the "
                      "runtime shield)")
    kind = _registered_list if many else _registered
    s.add_argument(flag, type=kind("method", _methods, _method), metavar="{" + ",".join(_methods())
                   + "}" + (",..." if many else ""), **kwargs)


def runtime_args(s: argparse.ArgumentParser) -> None:
    """``--monitor`` and ``--scenario`` (train, reproduce)."""
    from amarl_sim.runtime.scenarios import SCENARIOS

    s.add_argument("--monitor", action="store_true",
                   help="the runtime monitor: alarms when the plant leaves its abstraction, "
                   "re-synthesis between episodes (AMARL)")
    s.add_argument("--scenario", default=None, type=_scenario_text,
                   help="a plant change mid-run, <name>:<parameters>@<episode>, the name one of "
                   f"{', '.join(SCENARIOS)} (amarl scenarios lists them)")


def _scenario_text(text: str) -> str:
    """``--scenario``'s value: an empty one is a mistake (a shell variable that was not set),
    not 'no scenario'."""
    if not text.strip():
        raise argparse.ArgumentTypeError("empty: give <name>:<parameters>@<episode> (amarl "
                                         "scenarios lists them), or leave --scenario out")
    return text


def cmd_reproduce(args: argparse.Namespace, files: PlantFiles | None = None) -> int:
    from amarl_sim.experiments.preflight import reproduce_config
    from amarl_sim.experiments.reproduce import run

    res = run(reproduce_config(args), files)
    print((res.out / "summary.md").read_text())
    print(f"figures: {', '.join(str(f) for f in res.figures)}\nruns: {res.out}/runs/")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from amarl_sim.experiments import policy

    out = policy.export(args.run_dir, args.out or Path(args.run_dir) / "policy.json")
    print(f"wrote {out} (the greedy policy of {args.run_dir})")
    return EXIT_OK


def cmd_play(args: argparse.Namespace) -> int:
    from amarl_sim.env import RenderConfig
    from amarl_sim.experiments.play import PlayConfig, format_report, run

    report = run(PlayConfig(policy=args.policy, episodes=args.episodes, seed=args.seed,
                            video=args.video, render=RenderConfig(view=args.view),
                            world=args.world, fleet=args.fleet,
                            noise=args.noise, progress=not args.json))
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        print(format_report(report))
    ok = all(ep["outcome"] == "success" for ep in report["episodes"])
    return EXIT_OK if ok else EXIT_FAILED


class _Given(argparse.Action):
    """Stores an option's value and notes that it was given: ``reproduce --config`` yields to
    the flags given, and only to those."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        setattr(namespace, self.dest, values)
        namespace.given = {*getattr(namespace, "given", ()), self.dest}


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default after its help, except where there is none to show."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.nargs == 0:  # no default, or an on/off flag
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose ``--help`` shows every option's default (subcommands too:
    ``add_subparsers`` makes its parsers of the parent's class)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs) -> argparse.Action:
        suppressed = kwargs.get("default") is argparse.SUPPRESS or kwargs.get("action") in ("version", "help")
        if args and args[0].startswith("-") and not kwargs.get("help") and not suppressed:
            # argparse prints no line for an option without help, and so hides its default.
            kwargs["help"] = "(default: %(default)s)"
        return super().add_argument(*args, **kwargs)


def cmd_paper(args: argparse.Namespace) -> int:
    from amarl_sim.experiments.paper import PaperConfig, run

    maps = tuple(m.strip().upper() for m in args.maps.split(",") if m.strip())
    out = run(PaperConfig(maps=maps, seeds=args.seeds, episodes=args.episodes,
                          workers=args.workers, out=args.out, methods=args.methods,
                          learners=args.learners or (), quick=args.quick, backend=args.backend,
                          address=args.address))
    print((out / "report.md").read_text())
    print(f"report: {out / 'report.md'} and {out / 'report.html'}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from amarl_sim.experiments.paper import check, publish, write_report

    source = Path(args.folder)
    if args.check:
        page = Path(args.check).with_suffix(".md")
        diffs = check(source, page)
        if diffs:
            print(f"amarl: {page} differs from what the records in {source} give "
                  f"({len(diffs)} lines):", file=sys.stderr)
            for d in diffs[:20]:
                print(f"  {d}", file=sys.stderr)
            return 1
        print(f"{page}: every number agrees with the records in {source}")
        return 0
    if args.publish:
        page = publish(source, Path(args.publish))
        print(f"wrote {page} and the records, allocations and figures under {args.publish}/")
        return 0
    page = write_report(source)
    print(f"wrote {page} and {page.with_suffix('.html')} (figures embedded)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from amarl_sim import __version__
    from amarl_sim.synthesis import DEFAULT_ENCODING, synthesis_encodings
    from amarl_sim.synthesis.select import SELECTION_RULES

    ap = _Parser(prog="amarl", description=__doc__)
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}",
                    help="print the version and exit")
    sub = ap.add_subparsers(dest="command", required=True)

    s = sub.add_parser("worlds", help="list the bundled worlds")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    s.set_defaults(func=cmd_worlds)
    from amarl_sim.world_generator import add_generate_args

    add_generate_args(s.add_subparsers(dest="worlds_action").add_parser(
        "generate", help="write a generated world file (scaling studies)"))

    def plant_args(s: argparse.ArgumentParser, fleet_default: str = "runner,runner") -> None:
        s.add_argument("world", help="bundled world (C, A, B, E) or a world file")
        s.add_argument(
            "--fleet", default=fleet_default, help="robot types, e.g. runner,runner,scutum"
        )
        s.add_argument("--fleet-file", default=None, help="fleet file defining the robot types")

    def noise_arg(s: argparse.ArgumentParser, **extra) -> None:
        s.add_argument(
            "--noise", default="on", type=_on_off, metavar="{on,off}",
            help="the plant's disturbances (docs/physics.md, 'Noise'); off: the deterministic "
            "plant, the same whatever the seed", **extra,
        )

    def backend_args(s: argparse.ArgumentParser, **extra) -> None:
        s.add_argument("--workers", type=int, default=2, **extra,
                       help="local processes (--backend local), or the CPUs of the local Ray "
                       "started without --address")
        s.add_argument("--backend", default="local", choices=["local", "ray"], **extra,
                       help="where the runs execute: a local process pool, or Ray "
                       "(pip install '.[ray]'; docs/cluster.md)")
        s.add_argument("--address", default=None, **extra,
                       help="Ray cluster: auto (this node's), host:port of the head, or "
                       "ray://host:port; default: a local Ray for this sweep")

    def encoding_arg(s: argparse.ArgumentParser, **extra) -> None:
        s.add_argument("--encoding", default=DEFAULT_ENCODING, choices=list(synthesis_encodings()),
                       help="the abstract MDP's encoding (synthesis/prism), or compositional: each "
                            "robot's share verified on its own model (synthesis/compositional.py)",
                       **extra)

    def view_arg(s: argparse.ArgumentParser) -> None:
        s.add_argument("--view", default="overview", choices=["overview", "topdown", "both"],
                       help="the video's cameras: overview, top-down over the dose map with "
                       "the robots' trails, or both side by side")

    s = sub.add_parser("show", help="draw a top-down picture of a world")
    plant_args(s)
    s.add_argument("--out", default="map.png", help="PNG file to write")
    s.set_defaults(func=cmd_show)

    s = sub.add_parser("rollout", help="drive routes in the physics and report energy and risk")
    plant_args(s)
    s.add_argument(
        "--route",
        action="append",
        metavar="ROBOT=T1,T2,...",
        help="targets of one robot, e.g. robot_0=p1,p2,depot (repeat per robot)",
    )
    s.add_argument("--seed", type=int, default=0)
    noise_arg(s)
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.add_argument("--video", default=None, help="write an H.264 video with a HUD (.mp4)")
    view_arg(s)
    s.set_defaults(func=cmd_rollout)

    s = sub.add_parser("synth", help="derive the abstract MDP, synthesise a verified allocation")
    plant_args(s)
    s.add_argument("--out", default=None, help="output folder (default runs/synth_<world>)")
    s.add_argument(
        "--select", default="min-risk", choices=list(SELECTION_RULES),
        help="min-risk: the least-risk allocation whose AMARL mask keeps the limits (else the "
        "paper's rule, marked as needing the shield); paper-min-risk: the paper's rule",
    )
    s.add_argument(
        "--confidence", type=float, default=0.95,
        help="confidence of the table's bounds and of the claim (team calibration)",
    )
    s.add_argument(
        "--calibration", default="team", choices=["team", "targeted", "solo"],
        help="team: the fleet in the noisy plant, bounds with confidence; targeted: the same, "
        "every leg and inspection sampled a little first and only those the chosen "
        "allocation can use to the full samples (the others provisional: no claim rests on "
        "them); solo: one robot alone, means (a reference)",
    )
    s.add_argument(
        "--near-legs", type=int, default=0, metavar="K",
        help="with --calibration targeted: its first pass drives only the legs between each "
        "place and its K nearest places, and the dock's; the others are priced from the path "
        "model and driven only if an allocation chosen uses them (0: every leg)",
    )
    s.add_argument("--workers", type=int, default=None,
                   help="processes for the team calibration (default: every core)")
    noise_arg(s)
    encoding_arg(s)
    s.add_argument(
        "--validate",
        type=int,
        default=0,
        metavar="K",
        help="run the selected allocation K times in the physics",
    )
    s.add_argument(
        "--calibration-rollouts",
        type=int,
        default=3,
        metavar="N",
        help="physics rollouts per option of the solo calibration",
    )
    s.add_argument("--json", action="store_true", help="print the result as JSON")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("train", help="learn in the physics, as RL or AMARL")
    plant_args(s)
    learner_arg(s, default="wolf_phc")
    method_arg(s, default="amarl")
    s.add_argument("--episodes", type=int, default=200)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default=None, help="run folder (default runs/<world>__<method>__...)")
    s.add_argument(
        "--allocation", default=None, help="allocation.json for AMARL (else synthesised)"
    )
    s.add_argument("--learner-set", action="append", metavar="FIELD=VALUE",
                   help="a field of the learner's settings (repeatable), e.g. plants=2 for "
                        "MAPPO's batches collected by two plants (docs/deep_marl.md); the run "
                        "keeps them in learner_config.json")
    noise_arg(s)
    encoding_arg(s)
    runtime_args(s)
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("play", help="run a trained policy greedily in the physics, with a video")
    s.add_argument("policy", help="policy file (policy.json, or one amarl export wrote)")
    s.add_argument("--episodes", type=int, default=5)
    s.add_argument("--seed", type=int, default=0,
                   help="episode e runs with physics seed SEED x 100003 + e")
    noise_arg(s)
    s.add_argument("--video", default=None, help="write every episode into an H.264 video (.mp4)")
    view_arg(s)
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.add_argument("--world", default=None, help="another world (its hash must match the policy's)")
    s.add_argument("--fleet", default=None, help="another fleet (its hash must match the policy's)")
    s.set_defaults(func=cmd_play)

    s = sub.add_parser("export", help="write a finished training run's greedy policy (policy.json)")
    s.add_argument(
        "run_dir", help="the run folder amarl train wrote (also one from before policy.json)"
    )
    s.add_argument("--out", default=None, help="policy file to write (default RUN_DIR/policy.json)")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser(
        "reproduce", help="the paper's experiment on one map: every learner, RL and AMARL"
    )
    s.add_argument("world", nargs="?", default=None, help="a bundled world (C, A, B, E) or a world file (default: --config's)")
    s.add_argument("--config", default=None,
                   help="the grid's settings, a YAML file (experiments/map_c.yaml); the flags "
                   "given here replace its fields")
    s.add_argument("--seeds", type=int, default=5, action=_Given)
    s.add_argument("--episodes", type=int, default=200, action=_Given)
    backend_args(s, action=_Given)
    learner_arg(s, "--learners", default=None, action=_Given,
                help=f"comma-separated, of: {', '.join(_learners())} (default: the paper's)"
                + _learner_extras())
    s.add_argument("--fleet", default=None, action=_Given,
                   help="robot types, e.g. runner,runner,scutum (default: the paper's)")
    s.add_argument("--fleet-file", default=None, action=_Given,
                   help="fleet file defining the robot types (default: the bundled one)")
    method_arg(s, "--methods", default="rl,amarl", action=_Given)
    s.add_argument("--out", default=None, action=_Given,
                   help="output folder (default runs/map_<world>)")
    noise_arg(s, action=_Given)
    encoding_arg(s, action=_Given)
    s.add_argument(
        "--calibration", dest="calibration_mode", default="team", choices=["team", "targeted"],
        action=_Given,
        help="the grid's team calibration: team (every leg and inspection to its full samples) "
        "or targeted (those the chosen allocations can use; amarl synth --calibration targeted)",
    )
    s.add_argument("--near-legs", type=int, default=0, metavar="K", action=_Given,
                   help="with --calibration targeted: its first pass drives only the legs between "
                   "each place and its K nearest places, and the dock's (0: every leg)")
    runtime_args(s)
    s.set_defaults(func=cmd_reproduce)

    s = sub.add_parser("scenarios", help="the plant changes --scenario injects, and what each changes")
    s.set_defaults(func=cmd_scenarios)

    s = sub.add_parser("paper", help="the paper's three experiments and the shield, one report")
    s.add_argument("--maps", default="C,A,B", help="comma-separated maps")
    s.add_argument("--seeds", type=int, default=5)
    s.add_argument("--episodes", type=int, default=200)
    backend_args(s)
    method_arg(s, "--methods", default="rl,amarl,amarl-shield")
    learner_arg(s, "--learners", default=None,
                help=f"comma-separated, of: {', '.join(_learners())} (default: each map's paper "
                "learners)" + _learner_extras())
    s.add_argument("--quick", action="store_true",
                   help="a few minutes: 1 seed x 3 episodes, one learner per map")
    s.add_argument("--out", default="runs/paper", help="output folder")
    s.set_defaults(func=cmd_paper)

    s = sub.add_parser("report", help="the report of a paper folder, published or checked")
    s.add_argument("folder", help="an amarl paper folder (map_<x>/ inside), or published "
                   "records (docs/results)")
    what = s.add_mutually_exclusive_group()
    what.add_argument("--check", default=None, metavar="DIR",
                      help="recompute DIR.md (e.g. docs/results.md) from the records in the "
                      "folder and fail on a difference: `report docs/results --check "
                      "docs/results` checks the published page, `report runs/paper --check "
                      "docs/results` whether a run of yours gives it again")
    what.add_argument("--publish", default=None, metavar="DIR",
                      help="copy the records, allocations and figures into DIR and write DIR.md")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("demo", help="the main job: Map C's picture, a rollout, a quick experiment")
    s.add_argument("--out", default="runs/demo", help="output folder")
    s.add_argument("--seeds", type=int, default=2, help="seeds of the quick experiment")
    s.add_argument(
        "--episodes",
        type=int,
        default=20,
        help="episodes per run of the quick experiment (0: skip it)",
    )
    s.add_argument("--workers", type=int, default=2)
    view_arg(s)
    s.set_defaults(func=cmd_demo)
    return ap


def load_plugins() -> list[str]:
    """Load every plugin of :data:`PLUGIN_GROUP` (calling it where it is a function); returns
    their names.

    Raises:
        ConfigError: a plugin that fails to load, named with the package entry that declares it.
    """
    from importlib.metadata import entry_points

    names = []
    for entry in entry_points(group=PLUGIN_GROUP):
        try:
            loaded = entry.load()
            if callable(loaded):
                loaded()
        except Exception as exc:
            raise ConfigError(f"plugin {entry.name} ({entry.value})", PLUGIN_GROUP,
                              f"failed to load: {type(exc).__name__}: {exc}",
                              "fix the plugin, or uninstall the package that declares it") from exc
        names.append(entry.name)
    return names


def main(argv: list[str] | None = None) -> int:
    from amarl_sim.experiments.preflight import check_args
    from amarl_sim.util import interrupts

    try:
        with interrupts.sigterm_raises():
            load_plugins()  # before the parser: its choices list what they register
            args = build_parser().parse_args(argv)
            checked = check_args(args)  # reads the world and fleet, once
            for warning in checked.warnings:
                print(f"amarl: warning: {warning}", file=sys.stderr)
            # The world and fleet go to the commands that have them; the others take args.
            code = args.func(args, checked.files) if checked.files else args.func(args)
            sys.stdout.flush()  # a closed pipe shows here, not at exit
            return code
    except ConfigError as exc:
        print(f"amarl: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except InfeasibleError as exc:
        print(f"amarl: {exc}", file=sys.stderr)
        return EXIT_NO_SAFE_POLICY
    except BackendError as exc:
        # Not a bug of ours (a kill, the memory, a lost node): named, without a traceback.
        print(f"amarl: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except (KeyboardInterrupt, interrupts.Terminated) as exc:
        # Under `python -m`, CPython kills itself with SIGINT at exit, whatever we return, when
        # the KeyboardInterrupt last passed through code run from a string (a dataclass being
        # made, a namedtuple): runpy's caller saw it "unhandled". Evaluating a string resets
        # that flag, so the shell sees 130, as it does from the `amarl` script.
        exec("None")
        interrupts.close_progress_bars()
        print(f"amarl: {interrupts.INTERRUPTED}", file=sys.stderr)
        is_term = isinstance(exc, interrupts.Terminated)
        return interrupts.EXIT_SIGTERM if is_term else interrupts.EXIT_SIGINT
    except BrokenPipeError:
        # The reader went away (`amarl worlds --json | head`): stop quietly, as a killed writer.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except Exception:
        # Not 1, which says that a mission failed: scripts can tell a crash from a failure.
        traceback.print_exc()
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
