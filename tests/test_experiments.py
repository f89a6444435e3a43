"""The experiment scripts in ``experiments/`` and their settings files.

Each script runs with ``--quick`` (one seed, two episodes, AMARL's table from one solo drive
per option: the solo calibration of ``test_synthesis_maps``, shared through the session cache);
the settings files are read by ``amarl reproduce --config``, whose given flags replace fields.
"""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest
import yaml

from amarl_sim import cli
from amarl_sim.experiments.preflight import reproduce_config
from amarl_sim.experiments.reproduce import CONFIG_FIELDS, load_config, read_config
from amarl_sim.util.errors import ConfigError

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
#: Script -> (world, fleet, the paper's learners).
SCRIPTS = {
    "map_c": ("C", "runner,runner", ("iql", "team_q", "wolf_phc")),
    "map_a": ("A", "runner,runner", ("iql", "wolf_phc")),
    "map_b": ("B", "runner,runner,scutum", ("iql",)),
}


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _args(*argv: str):
    return cli.build_parser().parse_args(["reproduce", *argv])


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_settings_files_hold_the_papers_grids(name):
    world, fleet, learners = SCRIPTS[name]
    cfg = load_config(EXPERIMENTS / f"{name}.yaml")
    assert (cfg.world, cfg.fleet, cfg.learners) == (world, fleet, learners)
    assert cfg.methods == ("rl", "amarl", "amarl-shield")
    assert cfg.episodes == 200 and cfg.seeds >= 3 and cfg.out == f"runs/{name}"
    # The same grid from the command line.
    assert reproduce_config(_args("--config", str(EXPERIMENTS / f"{name}.yaml"))) == cfg


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_script_runs_quick(name, tmp_path, capsys):
    world, fleet, _ = SCRIPTS[name]
    out = tmp_path / name
    assert _script(name).main(["--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith(f"# Map {world}: RL, AMARL and AMARL + shield")
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == sorted(f"{world}__{m}__iql__seed0" for m in ("rl", "amarl", "amarl-shield"))
    for run in runs:
        config = json.loads((out / "runs" / run / "config.json").read_text())
        assert (config["world"], config["fleet"], config["episodes"]) == (world, fleet, 2)
        with (out / "runs" / run / "episodes.csv").open(newline="") as f:
            assert {int(r["episode"]) for r in csv.DictReader(f)} == {0, 1}
    summary = json.loads((out / "summary.json").read_text())
    assert [r["method"] for r in summary] == ["rl", "amarl", "amarl-shield"]
    assert (out / "risk.png").stat().st_size > 0 and (out / "battery.png").stat().st_size > 0
    assert (out / "synthesis" / "allocation.json").exists()


def test_given_flags_replace_the_files_fields_and_only_those(tmp_path):
    settings = str(EXPERIMENTS / "map_b.yaml")
    cfg = reproduce_config(_args("--config", settings, "--seeds", "5", "--methods", "rl"))
    # --seeds 5 is the flag's default, given: it replaces the file's 3.
    assert (cfg.seeds, cfg.methods) == (5, ("rl",))
    assert (cfg.world, cfg.fleet, cfg.learners, cfg.episodes) == (
        "B", "runner,runner,scutum", ("iql",), 200,
    )
    assert reproduce_config(_args("A", "--config", settings)).world == "A"
    off = reproduce_config(_args("--config", settings, "--noise", "off", "--out", "x"))
    assert (off.noise, off.out) == (False, "x")
    # Without --config the flags and their defaults, as before.
    plain = reproduce_config(_args("C"))
    assert (plain.seeds, plain.methods, plain.learners, plain.out) == (5, ("rl", "amarl"), (), "")


@pytest.mark.parametrize(
    "text, field, words",
    [
        ("world: C\nepisode: 3\n", "episode", "unknown setting"),
        ("world: C\nseeds: two\n", "seeds", "expected a whole number"),
        ("world: C\nseeds: true\n", "seeds", "expected a whole number"),
        ("world: C\nseeds: 0\n", "seeds", "must be >= 1"),
        ("world: C\nmethods: [rl, ppo]\n", "methods", "unknown method 'ppo'"),
        ("world: C\nlearners: []\n", "learners", "no name given"),
        ("world: C\nnoise: 1\n", "noise", "expected true or false"),
        ("world: C\nencoding: fast\n", "encoding", "unknown synthesis encoding 'fast'"),
        ("world: C\nencoding: [compositional]\n", "encoding", "use one of: allocation, "
         "sortie, paper, compositional"),
        ("- C\n", "(top level)", "expected a mapping of settings"),
        ("world: C\nworld: A\n", "world", "twice"),
        ("world: C\ncalibration: solo\n", "calibration", "use one of: team, targeted"),
        ("world: C\nnear_legs: 3\n", "near_legs", "add --calibration targeted"),
        ("world: C\ncalibration: targeted\nnear_legs: -1\n", "near_legs", "0 or more"),
        ("world: C\ncalibration: targeted\nnear_legs: two\n", "near_legs",
         "expected a whole number"),
    ],
)
def test_bad_settings_are_named_errors(tmp_path, text, field, words):
    f = tmp_path / "grid.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        read_config(f)
    assert (info.value.source, info.value.field) == (str(f), field)
    assert words in str(info.value)


def test_the_synthesis_encoding_comes_from_the_file_or_the_flag_to_the_amarl_runs(tmp_path):
    from amarl_sim.experiments.reproduce import _jobs

    f = tmp_path / "grid.yaml"
    f.write_text("world: C\nmethods: [rl, amarl]\nencoding: compositional\n")
    assert read_config(f)["encoding"] == "compositional"
    cfg = reproduce_config(_args("--config", str(f)))
    assert cfg.encoding == "compositional"
    # the flag given replaces the file's; the default is the allocation encoding
    assert reproduce_config(_args("--config", str(f), "--encoding", "allocation")).encoding \
        == "allocation"
    assert reproduce_config(_args("C")).encoding == "allocation"
    jobs = _jobs(cfg, tmp_path / "grid", tmp_path / "grid" / "synthesis" / "allocation.json")
    assert {(j.method, j.encoding) for j in jobs} == {("rl", "allocation"),
                                                       ("amarl", "compositional")}
    with pytest.raises(SystemExit):  # argparse refuses what is not a choice
        _args("C", "--encoding", "fast")


def test_the_calibration_mode_comes_from_the_file_or_the_flag_to_the_grids_synthesis(tmp_path):
    from amarl_sim.experiments.reproduce import _check_grid_encoding
    from amarl_sim.plant import read_plant_files

    f = tmp_path / "grid.yaml"
    f.write_text("world: C\nmethods: [amarl]\nencoding: compositional\n"
                 "calibration: targeted\nnear_legs: 3\n")
    cfg = reproduce_config(_args("--config", str(f)))
    settings = cfg.team_calibration()
    assert (settings.mode, settings.near_legs, settings.target_encoding) == (
        "targeted", 3, "compositional")
    assert settings.noise is True
    # the flags given replace the file's; without either, every entry to its full samples
    full = reproduce_config(_args("--config", str(f), "--calibration", "team", "--near-legs", "0"))
    assert full.team_calibration().mode == "full"
    plain = reproduce_config(_args("C", "--noise", "off"))
    assert (plain.calibration_mode, plain.team_calibration().mode) == ("team", "full")
    assert plain.team_calibration().noise is False
    with pytest.raises(ConfigError, match="only the targeted calibration"):
        reproduce_config(_args("C", "--near-legs", "3"))
    # a grid folder whose table was calibrated in the other mode is refused, not resumed on it
    files = read_plant_files("C", "runner,runner", None)
    syn = tmp_path / "grid" / "synthesis"
    syn.mkdir(parents=True)
    allocation = (Path(__file__).resolve().parents[1] / "benchmarks" / "staging" / "grid" / "C"
                  / "C__amarl__iql__seed0" / "run" / "allocation.json")  # the paper grid's
    (syn / "allocation.json").write_text(allocation.read_text())
    (syn / "abstraction.json").write_text(json.dumps({"provenance": {"method": "team"}}))
    made = json.loads(allocation.read_text()).get("provenance", {}).get("encoding", "allocation")
    grid = reproduce_config(_args("C", "--methods", "amarl", "--encoding", made,
                                  "--calibration", "targeted"))
    with pytest.raises(ConfigError, match="calibrated in the mode .team.") as info:
        _check_grid_encoding(grid, syn / "allocation.json", files)
    assert info.value.fix.startswith("rerun with --calibration team")


def test_reproduce_config_errors_stop_the_command_before_any_work(tmp_path, capsys):
    f = tmp_path / "grid.yaml"
    f.write_text("world: C\nepisodes: 2\nworker: 1\n")
    assert cli.main(["reproduce", "--config", str(f)]) == 2
    err = capsys.readouterr().err
    assert f"amarl: error: {f}: worker: unknown setting" in err
    for name in CONFIG_FIELDS:
        assert name in err  # the fix lists what is allowed
    f.write_text("episodes: 2\n")
    assert cli.main(["reproduce", "--config", str(f)]) == 2
    assert f"{f}: world: no world given" in capsys.readouterr().err
    assert cli.main(["reproduce"]) == 2
    assert "amarl reproduce: world: no world given" in capsys.readouterr().err
    f.write_text("world: C\nout: " + str(f) + "\n")  # out names the settings file itself
    assert cli.main(["reproduce", "--config", str(f)]) == 2
    assert f"{f}: out: {f}: is an existing file, not a folder" in capsys.readouterr().err


def test_a_grid_of_a_robot_type_of_ones_own(tmp_path, capsys):
    # A fleet file with a type of one's own: the grid's settings file or the command line
    # names it, and every run of the grid is of that fleet.
    from amarl_sim import assets
    from amarl_sim.experiments.reproduce import _jobs

    data = yaml.safe_load(assets.fleet_file_path().read_text())
    data["robot_types"]["sprinter"] = {**data["robot_types"]["runner"], "max_speed_mps": 0.5}
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump(data))
    grid = tmp_path / "grid.yaml"
    grid.write_text(f"world: C\nfleet: [runner, sprinter]\nfleet_file: {fleet}\n")
    cfg = load_config(grid)
    assert (cfg.fleet, cfg.fleet_file) == ("runner,sprinter", str(fleet))
    assert reproduce_config(_args("C", "--fleet", "runner,sprinter", "--fleet-file", str(fleet),
                                  "--methods", "rl")).fleet_file == str(fleet)
    jobs = _jobs(cfg, tmp_path / "out", tmp_path / "out" / "synthesis" / "allocation.json")
    assert {(j.fleet, j.fleet_file) for j in jobs} == {("runner,sprinter", str(fleet))}
    # Without the file the type is unknown, and the message says where the types come from.
    assert cli.main(["reproduce", "C", "--fleet", "runner,sprinter", "--out",
                     str(tmp_path / "g")]) == 2
    assert "unknown robot type 'sprinter'" in capsys.readouterr().err


def test_a_grid_summary_names_the_runs_its_monitor_stopped(tmp_path):
    # A monitored run that found no safe allocation after a change stops early: the summary's
    # rows are over fewer episodes, and it says which runs and why.
    from amarl_sim.experiments.report import _methods_title, _resynthesis_lines

    for name, outcome, episodes in (("C__amarl__iql__seed0", "no-safe-allocation", 4),
                                    ("C__amarl__iql__seed1", "completed", 8)):
        run = tmp_path / "runs" / name
        run.mkdir(parents=True)
        (run / "runtime.json").write_text(json.dumps({"outcome": outcome, "episodes_run": episodes}))
    (tmp_path / "runs" / "C__amarl__iql__seed0" / "allocations.jsonl").write_text("{}\n")
    text = "\n".join(_resynthesis_lines(tmp_path))
    assert "re-synthesised mid-run in 1 run(s)" in text
    assert ("**1 run(s) stopped before their last episode**: C__amarl__iql__seed0 "
            "(no-safe-allocation after 4 episode(s))") in text
    assert "seed1" not in text.split("stopped before")[1]
    assert _methods_title(["amarl", "amarl-shield"]) == "AMARL against AMARL + shield"
    assert _methods_title(["rl", "amarl", "amarl-shield"]) == "RL, AMARL and AMARL + shield"


def test_map_e_settings_file_holds_its_fleet_and_both_learners():
    from amarl_sim.experiments.reproduce import ReproduceConfig, grid_fleet

    six = "runner,runner,runner,runner,scutum,scutum"
    cfg = load_config(EXPERIMENTS / "map_e.yaml")
    assert (cfg.world, cfg.fleet, cfg.learners) == ("E", six, ("iql", "wolf_phc"))
    assert cfg.methods == ("rl", "amarl", "amarl-shield") and cfg.out == "runs/map_e"
    assert cfg.encoding == "compositional"  # the default encoding is refused at its size
    assert reproduce_config(_args("--config", str(EXPERIMENTS / "map_e.yaml"))) == cfg
    # Without a fleet, a grid on Map E takes the six robots it is laid out for; the paper's
    # maps keep their own.
    assert grid_fleet(ReproduceConfig(world="E")) == six
    assert grid_fleet(ReproduceConfig(world="B")) == "runner,runner,scutum"
    assert grid_fleet(ReproduceConfig(world="worlds/map_e.yaml")) == "runner,runner"
