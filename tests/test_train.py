"""Training runs: records, determinism, resume after a kill, bad arguments, reproduce."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import pytest

from amarl_sim.experiments import train
from amarl_sim.experiments.train import CSV_FIELDS, TrainConfig
from amarl_sim.plant import read_plant_files
from amarl_sim.util.errors import ConfigError


def _allocation_file(tmp_path: Path, plant) -> Path:
    data = {
        "robots": [{"robot_id": "robot_0", "points": ["p1", "p4"]},
                   {"robot_id": "robot_1", "points": ["p2", "p3"]}],
        "provenance": {"world_hash": plant.world.hash, "fleet_hash": plant.fleet.hash},
    }
    f = tmp_path / "allocation.json"
    f.write_text(json.dumps(data))
    return f


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]


@pytest.mark.parametrize("learner", ["iql", "team_q", "wolf_phc"])
def test_train_writes_records(tmp_path: Path, plant_c, learner: str) -> None:
    cfg = TrainConfig(world="C", learner=learner, method="amarl", episodes=2, seed=1,
                      out=str(tmp_path / "run"), progress=False,
                      allocation_file=str(_allocation_file(tmp_path, plant_c)))
    res = train.run(cfg)
    out = Path(res.out)
    rows = _rows(out / "episodes.csv")
    assert len(rows) == 2 * 2 and set(rows[0]) == set(CSV_FIELDS) - {"wall_time_s"}
    for f in ("config.json", "allocation.json", "learner_state.json", "risk.png", "battery.png"):
        assert (out / f).exists(), f
    assert all(r["battery_category"] in ("Failed", "Acceptable", "Efficient", "Highly Efficient")
               for r in rows)


def test_same_seed_same_records(tmp_path: Path, plant_c) -> None:
    runs = []
    for name in ("a", "b"):
        cfg = TrainConfig(world="C", learner="iql", method="rl", episodes=3, seed=4,
                          out=str(tmp_path / name), progress=False)
        runs.append(_rows(Path(train.run(cfg).out) / "episodes.csv"))
    assert runs[0] == runs[1]


def test_killed_run_resumes_to_the_same_records(tmp_path: Path, plant_c, monkeypatch) -> None:
    def cfg(name: str) -> TrainConfig:
        return TrainConfig(world="C", learner="wolf_phc", method="rl", episodes=4, seed=2,
                           out=str(tmp_path / name), progress=False)

    whole = _rows(Path(train.run(cfg("whole")).out) / "episodes.csv")
    real_checkpoint = train._checkpoint

    def dying_checkpoint(out, episodes_done, learner):
        real_checkpoint(out, episodes_done, learner)
        if episodes_done == 2:
            raise KeyboardInterrupt  # killed after the second episode

    monkeypatch.setattr(train, "_checkpoint", dying_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        train.run(cfg("killed"))
    monkeypatch.setattr(train, "_checkpoint", real_checkpoint)
    assert len(_rows(tmp_path / "killed" / "episodes.csv")) == 2 * 2
    resumed = _rows(Path(train.run(cfg("killed")).out) / "episodes.csv")
    assert resumed == whole


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"learner": "sarsa"}, "learner"),
        ({"method": "safe"}, "method"),
        ({"episodes": 0}, "episodes"),
    ],
)
def test_bad_arguments(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        TrainConfig(**kwargs)
    assert info.value.field == field


def test_allocation_for_another_world_is_refused(tmp_path: Path, plant_c) -> None:
    f = _allocation_file(tmp_path, plant_c)
    data = json.loads(f.read_text())
    data["provenance"]["world_hash"] = "0123456789abcdef"
    f.write_text(json.dumps(data))
    cfg = TrainConfig(world="C", learner="iql", method="amarl", episodes=1, out=str(tmp_path / "r"),
                      progress=False, allocation_file=str(f))
    with pytest.raises(ConfigError, match="made for another world"):
        train.run(cfg)


def test_unknown_world_and_robot_type(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="neither a bundled world"):
        train.run(TrainConfig(world="Z", episodes=1, out=str(tmp_path / "z"), progress=False))
    with pytest.raises(ConfigError, match="unknown robot type"):
        train.run(TrainConfig(world="C", fleet="runner,tank", episodes=1, out=str(tmp_path / "t"),
                              progress=False))


def test_shielded_amarl_run_records_its_budgets(tmp_path: Path, plant_c) -> None:
    cfg = TrainConfig(world="C", learner="iql", method="amarl-shield", episodes=2, seed=1,
                      out=str(tmp_path / "run"), progress=False)
    out = Path(train.run(cfg).out)
    assert len(_rows(out / "episodes.csv")) == 2 * 2
    shield = json.loads((out / "shield.json").read_text())
    assert sum(shield["budgets"].values()) == pytest.approx(0.1)  # Map C's bound, shared
    for rid, least in shield["least_risk_from_depot"].items():
        assert 0.0 < least <= shield["budgets"][rid]
    assert shield["energy_budgets_pct"] == {"robot_0": 70.0, "robot_1": 70.0}  # minimum 30 %
    # Its policy carries the table the shield decides on, and plays with the same budgets.
    from amarl_sim.experiments import play

    data = json.loads((out / "policy.json").read_text())
    assert data["method"] == "amarl-shield" and data["shield"]["abstraction"]["legs"]
    report = play.run(play.PlayConfig(policy=str(out / "policy.json"), episodes=1,
                                      progress=False))
    assert report["method"] == "amarl-shield" and "retired" in report["episodes"][0]["shield"]


def test_noisy_shielded_episodes_on_map_c_stay_under_the_bound(tmp_path: Path, plant_c) -> None:
    # The noisy plant, an exploring learner (the first episodes), the team-calibrated table:
    # every episode within the bound, every robot's options recorded with what they cost.
    cfg = TrainConfig(world="C", learner="wolf_phc", method="amarl-shield", episodes=6, seed=3,
                      out=str(tmp_path / "run"), progress=False)
    out = Path(train.run(cfg).out)
    rows = _rows(out / "episodes.csv")
    assert len({r["episode"] for r in rows}) == 6
    assert all(float(r["team_risk"]) <= 0.1 for r in rows)
    assert {r["outcome"] for r in rows} <= {"success", "failure", "stopped"}
    options = _rows(out / "options.csv")
    assert options and {o["robot"] for o in options} == {"robot_0", "robot_1"}
    for o in options:
        assert float(o["travel_energy_pct"]) <= float(o["energy_pct"]) + 1e-9
    alloc = json.loads((out / "allocation.json").read_text())
    assert alloc["claim"]["confidence"] == 0.95 and "amarl-shield" in alloc["claim"]["holds_for"]
    # Each statement on its own, and all at once by a union bound: Map C's risk factor and the
    # Runners' energy factor; the team's risk and two batteries. Two Runners of one mission
    # share its draws: the energy factor counts one ratio per mission (the worse Runner), so
    # the stated confidence needs no independence between them.
    claim = alloc["claim"]
    assert "for each statement on its own" in claim["sentence"]
    assert claim["joint"] == {"confidence_at_least": 0.9, "factors": 2,
                              "per_episode_probability_at_least": 0.85, "statements": 3}
    assert "with 90% confidence, every limit in an episode with probability at least 85%" in (
        claim["sentence"])
    assert "energy_factor_confidence_if_dependent" not in claim
    assert claim["energy_factor_samples"].startswith("one ratio per held-out mission and robot type")
    assert len(claim["assumptions"]) == 4 and not any(
        "robot-mission" in a or "share its draws" in a for a in claim["assumptions"])
    factors = json.loads((out / "synthesis" / "abstraction.json").read_text()
                         )["calibration"]["mission_factors"]
    runner = factors["energy"]["runner"]
    assert runner["per"] == "mission" and runner["bound"]["n"] <= factors["risk"]["bound"]["n"]
    assert runner["robot_missions"] > runner["bound"]["n"]  # two Runners a mission, one ratio
    assert f"runner x{runner['rho']:.3f} (from {runner['bound']['n']} missions" in " ".join(
        claim["why"])
    assert alloc["table_basis"].startswith("mean x mission factor")


def test_shield_refuses_an_allocation_it_cannot_use(tmp_path: Path, plant_c) -> None:
    # A hand-written allocation has no abstraction table beside it, nor verified risks.
    cfg = TrainConfig(world="C", learner="iql", method="amarl-shield", episodes=1, seed=0,
                      out=str(tmp_path / "run"), progress=False,
                      allocation_file=str(_allocation_file(tmp_path, plant_c)))
    with pytest.raises(ConfigError, match="abstraction"):
        train.run(cfg)
    (tmp_path / "abstraction.json").write_text(
        (Path(train.run(TrainConfig(world="C", learner="iql", method="amarl-shield", episodes=1,
                                    out=str(tmp_path / "ok"), progress=False)).out)
         / "synthesis" / "abstraction.json").read_text()
    )
    with pytest.raises(ConfigError, match="completed_risk"):
        train.run(cfg)
    assert not (tmp_path / "run" / "episodes.csv").exists()  # refused before any episode


def test_shield_and_monitor_refuse_a_table_of_another_synthesis(tmp_path: Path, plant_c) -> None:
    # The table beside an allocation sets the shield's budgets and the monitor's expectations:
    # one of another world, fleet or calibration is refused before any episode, naming it.
    from amarl_sim.synthesis.checks import check_allocation_table

    synth = Path(train.run(TrainConfig(world="C", learner="iql", method="amarl", episodes=1,
                                       out=str(tmp_path / "ok"), progress=False)).out) / "synthesis"
    alloc = json.loads((synth / "allocation.json").read_text())
    table = json.loads((synth / "abstraction.json").read_text())
    assert check_allocation_table(synth / "abstraction.json", alloc, "a.json").world == "C"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "allocation.json").write_text(json.dumps(alloc))
    for field, changed, message in (
        ("world_hash", {"world_hash": "0123456789abcdef"}, "another world"),
        ("fleet_hash", {"fleet_hash": "0123456789abcdef"}, "another fleet"),
        ("robots", {"robots": [["robot_0", "runner"], ["robot_1", "scutum"]]}, "not the allocation's"),
        ("basis", {"basis": "mean"}, "verified on"),
    ):
        (mine / "abstraction.json").write_text(json.dumps({**table, **changed}))
        with pytest.raises(ConfigError, match=message) as caught:
            check_allocation_table(mine / "abstraction.json", alloc, mine / "allocation.json")
        assert caught.value.field == field and caught.value.source.endswith("abstraction.json")
    for method, monitor in (("amarl-shield", False), ("amarl", True)):
        cfg = TrainConfig(world="C", learner="iql", method=method, episodes=1, progress=False,
                          monitor=monitor, out=str(tmp_path / f"run_{method}"),
                          allocation_file=str(mine / "allocation.json"))
        with pytest.raises(ConfigError, match="verified on"):
            train.run(cfg)
        assert not (tmp_path / f"run_{method}" / "episodes.csv").exists()


def test_a_results_pair_of_allocation_and_gzipped_table_guards_a_run(tmp_path: Path,
                                                                     plant_c) -> None:
    # The results keep an allocation and its table as map_e_allocation.json and
    # map_e_abstraction.json.gz: given the allocation, the shield and the monitor read that
    # table (gunzipped), and the run keeps its copy as abstraction.json.
    import gzip

    from amarl_sim.synthesis.checks import table_beside

    synth = Path(train.run(TrainConfig(world="C", learner="iql", method="amarl", episodes=1,
                                       out=str(tmp_path / "ok"), progress=False)).out) / "synthesis"
    pair = tmp_path / "results"
    pair.mkdir()
    alloc = pair / "map_c_allocation.json"
    alloc.write_bytes((synth / "allocation.json").read_bytes())
    text = (synth / "abstraction.json").read_text()
    assert table_beside(alloc) == pair / "abstraction.json"  # none there: the name to report
    with gzip.open(pair / "map_c_abstraction.json.gz", "wt") as fh:
        fh.write(text)
    assert table_beside(alloc) == pair / "map_c_abstraction.json.gz"
    (pair / "map_c_abstraction.json").write_text(text)
    assert table_beside(alloc) == pair / "map_c_abstraction.json"  # the plain file first
    (pair / "map_c_abstraction.json").unlink()
    cfg = TrainConfig(world="C", learner="iql", method="amarl-shield", episodes=1,
                      progress=False, monitor=True, out=str(tmp_path / "run"),
                      allocation_file=str(alloc))
    out = Path(train.run(cfg).out)
    assert (out / "abstraction.json").read_text() == text
    assert (out / "episodes.csv").exists() and (out / "shield.json").exists()
    # A table of another world in the pair: the monitor refuses it naming the gzipped table and
    # the allocation file given, not an allocation.json that is not there.
    with gzip.open(pair / "map_c_abstraction.json.gz", "wt") as fh:
        fh.write(json.dumps({**json.loads(text), "world_hash": "0123456789abcdef"}))
    cfg = replace(cfg, method="amarl", out=str(tmp_path / "run_monitor"))
    with pytest.raises(ConfigError, match="another world") as caught:
        train.run(cfg)
    assert caught.value.source.endswith("map_c_abstraction.json.gz")
    assert str(alloc) in str(caught.value) and str(pair / "allocation.json") not in str(
        caught.value)
    assert not (tmp_path / "run_monitor" / "episodes.csv").exists()
    (pair / "abstraction.json").write_text("{}")  # amarl synth's name beside it comes first
    assert table_beside(alloc) == pair / "abstraction.json"


def test_a_method_keeps_its_colour_whichever_methods_a_figure_shows() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from amarl_sim.experiments.report import plot_battery, plot_risk

    runs = [[0.05, 0.06], [0.07, 0.05]]
    colours = []
    for methods in (("RL", "AMARL"), ("AMARL", "AMARL + shield")):
        fig, (ax_risk, ax_line, ax_bar) = plt.subplots(3)
        curves = {m: runs for m in methods}
        plot_risk(ax_risk, curves, 0.1, "t")
        plot_battery(ax_line, ax_bar, curves, {m: {"Efficient": 1.0} for m in methods}, 30, "t")
        colours.append(
            {
                kind: {ln.get_label(): ln.get_color() for ln in ax.get_lines()}
                for kind, ax in (("risk", ax_risk), ("battery", ax_line))
            }
        )
        plt.close(fig)
    for kind in ("risk", "battery"):
        assert colours[0][kind]["AMARL"] == colours[1][kind]["AMARL"]
        assert colours[1][kind]["AMARL"] != colours[1][kind]["AMARL + shield"]


def test_too_few_seeds_for_a_band_are_drawn_one_curve_each() -> None:
    # With 2 seeds a 95 % t band is 12.7 standard errors wide and fills the plot: the seeds'
    # own curves are drawn instead, and the plot says so; from 3 seeds on, the band.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from amarl_sim.experiments.report import plot_risk

    for seeds, bands, lines in ((2, 0, 3), (3, 1, 1)):
        fig, ax = plt.subplots()
        plot_risk(ax, {"AMARL": [[0.04 + 0.001 * s, 0.05] for s in range(seeds)]}, 0.1, "t")
        fills = [c for c in ax.collections if isinstance(c, PolyCollection)]
        curves = [ln for ln in ax.get_lines() if list(ln.get_xdata()) == [1, 2]]  # not the bound
        notes = [t.get_text() for t in ax.texts]
        assert (len(fills), len(curves)) == (bands, lines)
        assert bool(notes) == (seeds < 3) and all("n = 2 seeds" in t for t in notes)
        plt.close(fig)


def test_amarl_without_an_allocation_reports_its_synthesis_on_stderr(tmp_path: Path, plant_c,
                                                                      capsys) -> None:
    res = train.run(TrainConfig(world="C", method="amarl", learner="iql", episodes=1,
                                out=str(tmp_path / "run"), progress=True))
    err = capsys.readouterr().err
    assert "synthesising map C's allocation with Storm" in err
    assert "synthesised map C: a safe allocation" in err
    assert (Path(res.out) / "synthesis" / "allocation.json").exists()


def test_a_fleet_given_as_a_list_is_the_fleet_given_as_text() -> None:
    assert TrainConfig(fleet=["runner", "scutum"]) == TrainConfig(fleet="runner,scutum")
    with pytest.raises(ConfigError, match="expected robot types"):
        TrainConfig(fleet=2)


def test_amarl_with_the_compositional_synthesis_on_map_c(tmp_path: Path, plant_c,
                                                         monkeypatch) -> None:
    from amarl_sim.abstraction.team import TeamCalibrationSettings
    from amarl_sim.experiments.reproduce import ReproduceConfig
    from amarl_sim.experiments.reproduce import run as reproduce
    from amarl_sim.experiments.synth import synthesise_plant

    cfg = TrainConfig(world="C", learner="iql", method="amarl", episodes=1, seed=0,
                      out=str(tmp_path / "run"), progress=False, encoding="compositional")
    out = Path(train.run(cfg).out)
    assert json.loads((out / "config.json").read_text())["encoding"] == "compositional"
    alloc = json.loads((out / "allocation.json").read_text())
    assert alloc["provenance"]["encoding"] == "compositional"
    assert (out / "synthesis" / "robots" / "robot_0.prism").exists()  # each robot's model
    # the same allocation as the default encoding's (the methods agree where both finish)
    default = synthesise_plant(plant_c, None, calibration=TeamCalibrationSettings(noise=True))
    assert [(r["robot_id"], r["points"], r["route"]) for r in alloc["robots"]] == [
        (r.robot_id, list(r.points), list(r.route)) for r in default.allocation.robots]
    assert alloc["completed_team_risk"] == pytest.approx(default.allocation.completed_team_risk,
                                                         rel=1e-9)
    # resumed with another encoding: refused, as any changed setting is
    with pytest.raises(ConfigError, match=r"encoding \('compositional' there, not now\)"):
        train.run(replace(cfg, encoding="allocation"))
    # a grid whose allocation another method made is refused before anything is planned
    grid = tmp_path / "grid"
    (grid / "synthesis").mkdir(parents=True)
    for name in ("allocation.json", "abstraction.json"):
        (grid / "synthesis" / name).write_text((out / "synthesis" / name).read_text())
    _no_planning(monkeypatch)
    with pytest.raises(ConfigError, match="synthesised with 'compositional', this grid's "
                                          "encoding is 'allocation'"):
        reproduce(ReproduceConfig(world="C", methods=("amarl",), learners=("iql",), seeds=1,
                                  episodes=1, out=str(grid), progress=False))
    assert not (grid / "runs").exists()


def test_the_default_encoding_leaves_the_run_record_as_it_was() -> None:
    record = train.settings_record(TrainConfig(world="C", learner="iql"))
    assert "encoding" not in record  # records made before the setting keep their bytes
    assert train.settings_record(TrainConfig(world="C", learner="iql", method="amarl",
                                             encoding="compositional"))["encoding"] \
        == "compositional"


@pytest.mark.parametrize("kwargs,words", [
    ({"encoding": "fast"}, "train: encoding: unknown synthesis encoding 'fast' (fix: use one "
                           "of: allocation, sortie, paper, compositional)"),
    ({"encoding": "compositional", "method": "rl"}, "RL synthesises no allocation"),
])
def test_a_bad_encoding_is_refused_by_name(kwargs: dict, words: str) -> None:
    # the monitor's re-synthesis takes the run's encoding: with --monitor it is accepted
    TrainConfig(world="C", method="amarl", encoding="compositional", monitor=True)
    with pytest.raises(ConfigError) as err:
        TrainConfig(**{"world": "C", "method": "amarl", **kwargs})
    assert err.value.field == "encoding" and words in str(err.value)


def test_train_and_reproduce_take_synths_encodings() -> None:
    from amarl_sim import cli

    parser = cli.build_parser()
    actions = {name: next(a for a in parser._subparsers._group_actions[0].choices[name]._actions
                          if a.dest == "encoding")
               for name in ("synth", "train", "reproduce")}
    for name in ("train", "reproduce"):
        assert (actions[name].choices, actions[name].help, actions[name].default) == (
            actions["synth"].choices, actions["synth"].help, "allocation"), name
    assert "compositional" in actions["synth"].choices
    assert parser.parse_args(["train", "C", "--encoding", "compositional"]).encoding \
        == "compositional"


def test_a_given_allocation_of_another_encoding_is_refused(tmp_path: Path, plant_c) -> None:
    f = _allocation_file(tmp_path, plant_c)  # no provenance encoding: not compositional's
    cfg = TrainConfig(world="C", learner="iql", method="amarl", episodes=1, progress=False,
                      out=str(tmp_path / "run"), allocation_file=str(f),
                      encoding="compositional")
    with pytest.raises(ConfigError, match=r"provenance.encoding: the allocation is of no "
                                          r"recorded encoding, the run's encoding is "
                                          r"'compositional'"):
        train.run(cfg)


MAP_E = str(Path(__file__).parent.parent / "worlds" / "map_e.yaml")


def _no_planning(monkeypatch) -> None:
    """Fail the test if anything is planned (the world's paths or a synthesis)."""
    import amarl_sim.plant

    def planned(*args, **kwargs):
        raise AssertionError("planning started")

    monkeypatch.setattr(amarl_sim.plant, "load_plant", planned)
    monkeypatch.setattr(amarl_sim.plant, "plan_options_for", planned)


def test_team_q_on_a_facility_plant_is_refused_before_planning(tmp_path: Path,
                                                               monkeypatch) -> None:
    _no_planning(monkeypatch)
    fleet = "runner,runner,runner,runner,scutum,scutum"
    out = tmp_path / "run"
    cfg = TrainConfig(world=MAP_E, fleet=fleet, learner="team_q", method="amarl", episodes=2,
                      out=str(out), progress=False)
    with pytest.raises(ConfigError) as err:
        train.run(cfg)
    text = str(err.value)
    assert text.startswith(f"train: learner: Team-Q on world E with the fleet {fleet} (6 robots, "
                           "24 points and the depot): its joint table holds 25^6 = 244,140,625 "
                           "Q values per joint state (1.82 GiB at 8 bytes each), over the "
                           "limit of 256 KiB per joint state"), text
    assert "fix: fewer robots, or a learner whose tables grow linearly in the robots (iql, " \
           "wolf_phc" in text and "raise max_joint_state_kib" in text
    assert not out.exists()  # nothing written either
    # the factored learners pass the same check, and so does a raised limit
    for learner in ("iql", "wolf_phc"):
        train.check_learner_fits(replace(cfg, learner=learner), read_plant_files(MAP_E, fleet))
    big = replace(cfg, learner_config={"max_joint_state_kib": 2.0**21, "max_joint_actions": 10**9})
    train.check_learner_fits(big, read_plant_files(MAP_E, fleet))


def test_team_q_grids_on_a_generated_plant_stop_before_planning(tmp_path: Path,
                                                                monkeypatch) -> None:
    from amarl_sim.experiments.reproduce import ReproduceConfig
    from amarl_sim.experiments.reproduce import run as reproduce
    from amarl_sim.world_generator import GeneratorSettings, write_world

    world = str(write_world(tmp_path / "plant.yaml", GeneratorSettings(rooms=4, points=12)))
    _no_planning(monkeypatch)
    # 13 options: 13^4 = 28,561 values (223 KiB) fit, 13^5 (2.83 MiB) do not
    train.check_learner_fits(TrainConfig(world=world, fleet="runner,runner,scutum,scutum",
                                         learner="team_q"),
                             read_plant_files(world, "runner,runner,scutum,scutum"))
    grid = ReproduceConfig(world=world, fleet="runner,runner,runner,scutum,scutum",
                           learners=("iql", "team_q"), methods=("rl",), seeds=1, episodes=2,
                           out=str(tmp_path / "grid"), progress=False)
    with pytest.raises(ConfigError, match=r"Team-Q on world gen_4r_12p_s0 .*13\^5 = 371,293 Q "
                                          r"values per joint state \(2.83 MiB"):
        reproduce(grid)
    assert not (tmp_path / "grid").exists()


@pytest.mark.parametrize("world,fleet", [
    ("C", "runner,runner"), ("A", "runner,runner"), ("B", "runner,runner,scutum"),
    ("B", "runner,runner,scutum,scutum"),  # the four robots on Map B: 9^4, 51 KiB
])
def test_team_q_fits_the_bundled_plants(world: str, fleet: str) -> None:
    cfg = TrainConfig(world=world, fleet=fleet, learner="team_q")
    train.check_learner_fits(cfg, read_plant_files(world, fleet))
