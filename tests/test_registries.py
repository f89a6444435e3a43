"""The registries are the one place of each choice: a learner registered from outside the
package trains, reproduces, reports and plays with no other edit; the command line's choices
come from the registries; one command reads its world and fleet once."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pytest

from amarl_sim import cli, fleet, world
from amarl_sim.abstraction.derive import SoloCalibrationSettings
from amarl_sim.experiments import reproduce, train
from amarl_sim.experiments.methods import METHODS, Method
from amarl_sim.experiments.train import TrainConfig
from amarl_sim.learners import LEARNERS, Learner, LearnerEntry, learner_entry, register_learner
from amarl_sim.runtime.scenarios import SCENARIOS
from amarl_sim.synthesis.prism import ENCODINGS
from amarl_sim.synthesis.select import SELECTION_RULES


@dataclass(frozen=True)
class FirstAllowedConfig:
    """The toy learner's one setting."""

    #: Pick the last allowed option instead of the first.
    last: bool = False


class FirstAllowed(Learner):
    """A learner from outside the package: it takes the first option its mask allows and
    learns nothing."""

    name: ClassVar[str] = "first_allowed"
    title: ClassVar[str] = "First-Allowed"

    def __init__(self, agents: Sequence[str], n_actions: int,
                 config: FirstAllowedConfig | None = None, seed: int = 0) -> None:
        super().__init__(agents, n_actions, seed)
        self.config = config if config is not None else FirstAllowedConfig()
        self.decisions = 0

    @classmethod
    def mission_defaults(cls, episodes: int) -> dict[str, Any]:
        return {"last": False}

    def act(self, agent: str, state: Any, mask: np.ndarray, joint_state: Any = None) -> int:
        self._check_agent(agent)
        self.decisions += 1
        allowed = np.flatnonzero(mask)
        return int(allowed[-1] if self.config.last else allowed[0])

    def greedy(self, agent: str, state: Any, mask: np.ndarray, joint_state: Any = None) -> int:
        return self.act(agent, state, mask, joint_state)

    def observe(self, agent: str, state: Any, action: int, reward: float, next_state: Any,
                next_mask: np.ndarray, done: bool, duration: float = 1.0, **_: Any) -> None:
        self._check_agent(agent)

    def state_dict(self) -> dict[str, Any]:
        return {**self._header(self.config), "decisions": self.decisions}

    def load_state_dict(self, data: Mapping[str, Any]) -> None:
        self._check_header(data)
        self.decisions = int(data["decisions"])
        self._restore_header(data)


@pytest.fixture
def first_allowed():
    """The toy learner, registered for one test and taken out after it."""
    entry = register_learner(FirstAllowedConfig, FirstAllowed)
    yield entry
    LEARNERS.pop(entry.name)


def test_the_registry_carries_what_a_learner_needs() -> None:
    entry = learner_entry("iql")
    assert isinstance(entry, LearnerEntry) and entry.title == "Independent-Q"
    # The settings amarl train has always laid under a run's own (learner_config.json).
    assert entry.mission_defaults(200) == {
        "alpha": 0.2, "gamma": 0.95, "time_unit_s": 10.0, "epsilon_start": 1.0,
        "epsilon_end": 0.05, "epsilon_decay_episodes": 120}
    assert list(entry.mission_defaults(200)) == ["alpha", "gamma", "time_unit_s",
                                                 "epsilon_start", "epsilon_end",
                                                 "epsilon_decay_episodes"]
    assert learner_entry("team_q").mission_defaults(1)["epsilon_decay_episodes"] == 1
    assert learner_entry("wolf_phc").mission_defaults(200) == {
        "alpha": 0.2, "gamma": 0.95, "time_unit_s": 10.0}
    with pytest.raises(ValueError, match="unknown learner 'sarsa'; valid learners are: iql"):
        learner_entry("sarsa")


def test_a_name_is_registered_once(first_allowed) -> None:
    assert register_learner(FirstAllowedConfig, FirstAllowed) == first_allowed  # the same again

    class Other(FirstAllowed):
        pass

    with pytest.raises(ValueError, match="'first_allowed' is registered already"):
        register_learner(FirstAllowedConfig, Other)

    class Folder(FirstAllowed):
        name = "a__b"

    with pytest.raises(ValueError, match="without commas or '__'"):
        register_learner(FirstAllowedConfig, Folder)
    with pytest.raises(ValueError, match="must be a dataclass"):
        register_learner(dict, type("Plain", (FirstAllowed,), {"name": "plain"}))


def _choices(command: str, flag: str) -> str:
    """The usage text of one option of a subcommand."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    action = next(a for a in sub.choices[command]._actions if flag in a.option_strings)
    return action.metavar or "{" + ",".join(action.choices) + "}"


def test_cli_choices_come_from_the_registries(first_allowed) -> None:
    assert _choices("train", "--learner") == "{" + ",".join(LEARNERS) + "}"
    assert "first_allowed" in _choices("train", "--learner")
    assert _choices("train", "--method") == "{" + ",".join(METHODS) + "}"
    assert _choices("reproduce", "--learners").startswith("{" + ",".join(LEARNERS) + "}")
    assert _choices("paper", "--methods").startswith("{" + ",".join(METHODS) + "}")
    assert _choices("synth", "--select") == "{" + ",".join(SELECTION_RULES) + "}"
    assert _choices("synth", "--encoding") == "{" + ",".join([*ENCODINGS, "compositional"]) + "}"
    help_text = cli.build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    # (argparse wraps help at hyphens too: "motor-" ends a line, "loss" begins the next)
    assert all(name in "".join(help_text.split()) for name in SCENARIOS)
    # Parsed once, at the edge, into the types the library takes.
    args = cli.build_parser().parse_args(["train", "C", "--method", "amarl-shield",
                                          "--noise", "off", "--learner", "first_allowed"])
    assert args.method is Method.AMARL_SHIELD and args.noise is False
    args = cli.build_parser().parse_args(["reproduce", "C", "--methods", "rl,amarl-shield"])
    assert args.methods == (Method.RL, Method.AMARL_SHIELD) and args.noise is True


def test_a_bad_name_is_refused_with_the_registered_ones(capsys) -> None:
    for argv, message in (
        (["train", "C", "--method", "ppo"],
         "argument --method: unknown method 'ppo'; use one of: rl, amarl, amarl-shield"),
        (["reproduce", "C", "--learners", "iql,sarsa"],
         "argument --learners: unknown learner 'sarsa'; use one of: iql, team_q, wolf_phc"),
        (["synth", "C", "--select", "cheapest"], "argument --select: invalid choice: 'cheapest'"),
        (["rollout", "C", "--noise", "loud"],
         "argument --noise: invalid choice: 'loud' (choose from 'on', 'off')"),
    ):
        with pytest.raises(SystemExit) as exited:
            cli.main(argv)
        assert exited.value.code == 2
        assert message in capsys.readouterr().err


def test_train_config_holds_a_method() -> None:
    cfg = TrainConfig(method="rl")
    assert cfg.method is Method.RL and cfg.run_name == "C__rl__wolf_phc__seed0"
    assert json.dumps({"method": cfg.method}) == '{"method": "rl"}'  # config.json as before


class _Reads:
    """Counts the world files parsed (``world.parse_world``, which ``load_world`` calls) and
    the fleet files read (``fleet.load_robot_types`` reads through ``fleet.read_yaml``)."""

    def __init__(self, monkeypatch) -> None:
        self.files: list[str] = []
        for module, name, kind in ((world, "parse_world", "world"), (fleet, "read_yaml", "fleet")):
            original = getattr(module, name)

            def counted(*args, _original=original, _kind=kind, **kwargs):
                self.files.append(_kind)
                return _original(*args, **kwargs)

            monkeypatch.setattr(module, name, counted)


def test_one_train_command_reads_its_world_and_fleet_once(tmp_path, monkeypatch, capsys) -> None:
    reads = _Reads(monkeypatch)
    out = tmp_path / "run"
    argv = ["train", "C", "--learner", "iql", "--method", "rl", "--episodes", "2", "--out",
            str(out)]

    def interrupted(episodes_done: int) -> None:
        if episodes_done == 1:
            raise KeyboardInterrupt

    with monkeypatch.context() as mp:
        mp.setattr(train, "exit_if_asked", interrupted)
        assert cli.main(argv) == 130  # Ctrl-C after episode 1
    assert sorted(reads.files) == ["fleet", "world"]  # preflight, the run's checks, the plant
    assert "resuming" not in capsys.readouterr().err
    # The same command resumes, and says so on stderr, beside its progress bar.
    reads.files.clear()
    assert cli.main(argv) == 0
    assert "C__rl__iql__seed0: resuming at episode 1 of 2" in capsys.readouterr().err
    assert sorted(reads.files) == ["fleet", "world"]  # ... and the policy file's export
    assert json.loads((out / "policy.json").read_text())["learner"]["name"] == "iql"


def test_a_learner_from_outside_trains_reproduces_reports_and_plays(
    first_allowed, tmp_path, capsys, monkeypatch
) -> None:
    # train, from the command line
    run = tmp_path / "run"
    argv = ["train", "C", "--learner", "first_allowed", "--method", "rl", "--episodes", "2",
            "--out", str(run)]
    assert cli.main(argv) == 0
    assert json.loads((run / "learner_config.json").read_text()) == {"last": False}
    assert json.loads((run / "config.json").read_text())["learner"] == "first_allowed"
    state = json.loads((run / "learner_state.json").read_text())
    assert state["learner"] == "first_allowed" and state["decisions"] > 0
    capsys.readouterr()

    # reproduce (AMARL too, on the solo calibration's table), then the report of its folder
    grid = tmp_path / "paper" / "map_c"
    reads = _Reads(monkeypatch)
    result = reproduce.run(reproduce.ReproduceConfig(
        world="C", seeds=1, episodes=2, workers=1, out=str(grid), learners=("first_allowed",),
        methods=("rl", "amarl"), progress=False,
        calibration=SoloCalibrationSettings(rollouts=1)))
    assert sorted(reads.files) == ["fleet", "world"]  # the grid and its runs: read once
    runs = sorted(p.name for p in (grid / "runs").iterdir())
    assert runs == ["C__amarl__first_allowed__seed0", "C__rl__first_allowed__seed0"]
    assert "First-Allowed" in (result.out / "summary.md").read_text()
    assert cli.main(["report", str(tmp_path / "paper")]) == 0
    assert "First-Allowed" in (tmp_path / "paper" / "report.md").read_text()
    capsys.readouterr()

    # play its policy; once the learner is gone, the policy file is refused by name
    policy = grid / "runs" / "C__amarl__first_allowed__seed0" / "policy.json"
    assert cli.main(["play", str(policy), "--episodes", "1", "--json"]) in (0, 1)
    assert json.loads(capsys.readouterr().out)["learner"] == "first_allowed"
    LEARNERS.pop("first_allowed")
    try:
        assert cli.main(["play", str(policy), "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert "learner.name: unknown learner 'first_allowed'" in err
        assert "register it first (amarl_sim.learners.register_learner" in err
        assert cli.main(["export", str(run), "--out", str(tmp_path / "p.json")]) == 2
        assert "config.json: learner: unknown learner 'first_allowed'" in capsys.readouterr().err
    finally:
        register_learner(FirstAllowedConfig, FirstAllowed)


class OwnLoopPlayer:
    """A deep learner from outside the package, as its entry holds it: the player of what its
    own loop trained (here: the last or first allowed option, as the loop's state says)."""

    name: ClassVar[str] = "own_loop"
    title: ClassVar[str] = "Own-Loop"

    @classmethod
    def mission_defaults(cls, episodes: int) -> dict[str, Any]:
        return {}

    def __init__(self, agents: Sequence[str], n_actions: int, config: Any = None,
                 seed: int = 0) -> None:
        self.agents, self.n_actions, self.config = list(agents), n_actions, config
        self.last = None

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.last = bool(state["last"])

    def deciding(self, agent: str, mask: np.ndarray) -> None:
        pass

    def greedy(self, agent: str, state: Any, mask: np.ndarray, joint_state: Any = None) -> int:
        allowed = np.flatnonzero(mask)
        return int(allowed[-1] if self.last else allowed[0])


def own_loop(cfg, out, plant, env, runtime_from):
    """The plugin's training loop, in place of BenchMARL's: the records, a checkpoint after
    each episode, the settings and the state its player loads, the runtime returned."""
    from amarl_sim.env import OBSERVATION_VERSION
    from amarl_sim.experiments.checks import read_checkpoint
    from amarl_sim.experiments.run_records import EpisodeRecords
    from amarl_sim.sim.mission import RUN_SEED_STRIDE

    start, _ = read_checkpoint(out)
    runtime = runtime_from(start)
    (out / "learner_config.json").write_text(json.dumps({"last": True}))
    with EpisodeRecords(out, start, plant.world.mission) as records:
        for ep in range(start, cfg.episodes):
            obs, _ = env.reset(seed=cfg.seed * RUN_SEED_STRIDE + ep)
            while env.agents:
                obs, *_ = env.step({a: int(np.flatnonzero(obs[a]["action_mask"])[-1])
                                    for a in env.agents})
            records.write(ep, env.episode_report(), 0.0, 0.0)
            (out / "checkpoint.json").write_text(json.dumps(
                {"episodes_done": ep + 1, "observation_version": OBSERVATION_VERSION,
                 "learner": {"last": True}}))
    env.close()
    (out / "learner_state.json").write_text(json.dumps({"last": True}))
    return runtime


def test_a_plugins_deep_learner_brings_its_own_training_loop(tmp_path, capsys) -> None:
    with pytest.raises(ValueError, match="a trainer replaces a deep learner's loop"):
        register_learner(FirstAllowedConfig, FirstAllowed, trainer=own_loop)
    entry = register_learner(FirstAllowedConfig, OwnLoopPlayer, deep=True, trainer=own_loop)
    try:
        assert entry.trainer is own_loop
        run = tmp_path / "run"
        assert cli.main(["train", "C", "--learner", "own_loop", "--method", "rl",
                         "--episodes", "2", "--out", str(run)]) == 0
        rows = (run / "episodes.csv").read_text().splitlines()
        assert len(rows) == 1 + 2 * 2 and rows[0].startswith("episode,robot,")
        policy = json.loads((run / "policy.json").read_text())
        assert policy["learner"]["name"] == "own_loop" and policy["learner"]["state"] == {
            "last": True}
        capsys.readouterr()
        assert cli.main(["play", str(run / "policy.json"), "--episodes", "1", "--json"]) in (0, 1)
        assert json.loads(capsys.readouterr().out)["learner"] == "own_loop"
    finally:
        LEARNERS.pop("own_loop")


def test_a_learner_from_outside_runs_in_a_process_pool(first_allowed, tmp_path) -> None:
    # Fresh (spawned) workers have only the package's learners: the run's task brings its
    # entry, and the worker registers it again.
    grid = tmp_path / "grid"
    reproduce.run(reproduce.ReproduceConfig(
        world="C", seeds=2, episodes=1, workers=2, out=str(grid), learners=("first_allowed",),
        methods=("rl",), progress=False))
    for seed in (0, 1):
        state = json.loads((grid / "runs" / f"C__rl__first_allowed__seed{seed}" /
                            "learner_state.json").read_text())
        assert state["learner"] == "first_allowed"


def test_a_scenario_selection_rule_and_encoding_are_one_entry_each(monkeypatch, capsys) -> None:
    from types import SimpleNamespace

    from amarl_sim.plant import read_plant_files
    from amarl_sim.runtime.scenarios import ScenarioSpec, parse_scenario, register_scenario
    from amarl_sim.synthesis.prism import write_paper_model

    def parse_stuck(params, text, world, fleet):
        return {"robot": params}

    def apply_stuck(scenario, mission):
        mission.broken.add(scenario.robot)

    spec = ScenarioSpec("stuck", "stuck:<robot>@<episode>", "robot: a robot id",
                        "the robot's wheels jam", parse_stuck, apply_stuck)
    monkeypatch.setitem(SELECTION_RULES, "max-risk",
                        lambda points: max(points, key=lambda p: p.team_risk))
    monkeypatch.setitem(ENCODINGS, "paper-again", write_paper_model)
    register_scenario(spec)
    try:
        with pytest.raises(ValueError, match="registered already"):
            register_scenario(ScenarioSpec("stuck", "", "", "", parse_stuck, apply_stuck))
        files = read_plant_files("C", "runner,runner")
        stuck = parse_scenario("stuck:robot_1@3", files.world, files.fleet, 10)
        assert (stuck.kind, stuck.robot, stuck.episode) == ("stuck", "robot_1", 3)
        assert stuck.describe()["changes"] == "the robot's wheels jam"
        assert not stuck.changes_the_world
        mission = SimpleNamespace(broken=set())
        stuck.apply(mission)
        assert mission.broken == {"robot_1"}
        assert cli.main(["scenarios"]) == 0
        assert "stuck:<robot>@<episode>" in capsys.readouterr().out
        args = cli.build_parser().parse_args(["synth", "C", "--select", "max-risk",
                                              "--encoding", "paper-again"])
        assert (args.select, args.encoding) == ("max-risk", "paper-again")
        assert "stuck" in _choices_help("train", "--scenario")
    finally:
        from amarl_sim.runtime.scenarios import SCENARIOS as registered

        registered.pop("stuck")


def _choices_help(command: str, flag: str) -> str:
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return next(a for a in sub.choices[command]._actions if flag in a.option_strings).help


def test_a_plugins_learner_is_a_choice_of_the_command_line(monkeypatch, capsys) -> None:
    import importlib.metadata

    class Entry:
        name, value = "first", "tests.test_registries:register"

        def __init__(self, load):
            self.load = load

    def register():
        register_learner(FirstAllowedConfig, FirstAllowed)

    def broken():
        raise ImportError("no module named my_package")

    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda group: [Entry(lambda: register)] if group == cli.PLUGIN_GROUP
                        else [])
    try:
        with pytest.raises(SystemExit) as exited:
            cli.main(["train", "--help"])
        assert exited.value.code == 0
        usage = capsys.readouterr().out
        assert "{" + ",".join(LEARNERS) + "}" in usage and ",first_allowed}" in usage
    finally:
        LEARNERS.pop("first_allowed", None)
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: [Entry(lambda: broken)])
    assert cli.main(["worlds"]) == 2
    assert ("plugin first (tests.test_registries:register): amarl_sim.plugins: failed to load: "
            "ImportError: no module named my_package") in capsys.readouterr().err


def test_show_and_reproduce_read_their_world_and_fleet_once(tmp_path, monkeypatch) -> None:
    reads = _Reads(monkeypatch)
    assert cli.main(["show", "C", "--out", str(tmp_path / "c.png")]) == 0
    assert sorted(reads.files) == ["fleet", "world"]
    reads.files.clear()
    assert cli.main(["reproduce", "C", "--seeds", "2", "--episodes", "1", "--learners", "iql",
                     "--methods", "rl", "--workers", "1", "--out", str(tmp_path / "grid")]) == 0
    assert sorted(reads.files) == ["fleet", "world"]  # preflight, the grid, its two runs


def test_paper_reads_each_maps_world_and_fleet_once(tmp_path, monkeypatch) -> None:
    reads = _Reads(monkeypatch)
    assert cli.main(["paper", "--maps", "C", "--quick", "--methods", "rl", "--workers", "1",
                     "--out", str(tmp_path / "paper")]) == 0
    assert sorted(reads.files) == ["fleet", "world"]  # the checks, the grid, its run, the report
