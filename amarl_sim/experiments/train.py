"""``amarl train``: learn a patrol policy in the physics, as RL or as AMARL.

A run is an independent, resumable unit (world, fleet, method, learner, seed): it writes into
its own folder, appends one row per episode and robot to ``episodes.csv`` (flushed as written)
and checkpoints the learner after every episode, so that the same command after a kill resumes
and ends with the same records as a run that was never killed.

A tabular learner learns here, option by option (``run_episode``); a deep one (its registry
entry's ``deep``) in ``train_deep.py``, on whole episodes. Both write their records through
``run_records.py``, and the run's folder, plant, allocation, shield, policy file, summary and
figures are made here for both.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.env import OBSERVATION_VERSION, BatterySchedule, PatrolEnv, RewardConfig
from amarl_sim.experiments.checks import (
    check_allocation_file,
    check_same_learner_settings,
    check_same_settings,
    read_checkpoint,
    read_json_file,
    require_feasible,
)
from amarl_sim.experiments.methods import Method
from amarl_sim.experiments.run_records import (  # noqa: F401 (TEST_EXIT_*: the tests' hooks)
    CSV_FIELDS,
    OPTION_FIELDS,
    TEST_EXIT_AFTER_EPISODE,
    TEST_EXIT_MARKER,
    TEST_EXIT_STATUS,
    EpisodeRecords,
    check_observation_version,
    episode_may_start,
    exit_if_asked,
    say_resuming,
)
from amarl_sim.learners import LEARNERS, learner_config, learner_entry, make_learner
from amarl_sim.plant import PlantFiles, read_plant_files
from amarl_sim.sim.mission import RUN_SEED_STRIDE, check_run_seed
from amarl_sim.synthesis import DEFAULT_ENCODING, synthesis_encodings
from amarl_sim.synthesis.checks import check_allocation_table, table_beside
from amarl_sim.synthesis.shield import Shield
from amarl_sim.util.cachefile import write_text_atomic
from amarl_sim.util.errors import ConfigError
from amarl_sim.util.jsonfile import read_text
from amarl_sim.util.outpaths import check_output_dir
from amarl_sim.world import Mission


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Args:
        world: bundled world name or world file.
        fleet: robot types, e.g. ``runner,runner`` (or a list of their names).
        learner: a key of ``LEARNERS`` (a deep one, e.g. ``mappo``, needs the ``[marl]`` extra).
        method: ``rl``, ``amarl`` or ``amarl-shield`` (AMARL with the runtime shield); its
            text is made a :class:`Method` here, once.
        episodes: episodes to train.
        seed: seeds the physics of every episode and the learner.
        out: run folder.
        allocation_file: AMARL's allocation (``allocation.json``); synthesised when absent.
        learner_config: fields of the learner's config dataclass, over its registry entry's
            ``mission_defaults`` (the resolved settings are written to
            ``learner_config.json``).
        reward: reward terms.
        battery: the lenient-then-strict battery schedule.
        fleet_file: fleet file defining the robot types.
        noise: train in the noisy plant (the default) or, with ``False``, the deterministic one.
        progress: show a progress bar.
        monitor: the runtime monitor (AMARL only): alarms when the plant leaves its
            abstraction, and re-synthesis between episodes (``amarl_sim.runtime``).
        scenario: a plant change injected mid-run, ``<name>:<parameters>@<episode>``
            (``amarl scenarios`` lists them).
        encoding: how AMARL's allocation is synthesised when no ``allocation_file`` is given
            (``synthesis.synthesis_encodings()``: ``allocation``, the default, or
            ``compositional`` for plants whose team model would not fit); with one given, the
            method it was synthesised with (its provenance must say so).
    """

    world: str = "C"
    fleet: str = "runner,runner"
    learner: str = "wolf_phc"
    method: Method = Method.AMARL
    episodes: int = 200
    seed: int = 0
    out: str = ""
    allocation_file: str | None = None
    learner_config: dict[str, Any] = field(default_factory=dict)
    reward: RewardConfig = field(default_factory=RewardConfig)
    battery: BatterySchedule = field(default_factory=BatterySchedule)
    fleet_file: str | None = None
    noise: bool = True
    progress: bool = True
    monitor: bool = False
    scenario: str | None = None
    encoding: str = DEFAULT_ENCODING

    def __post_init__(self) -> None:
        if isinstance(self.fleet, list | tuple) and all(isinstance(t, str) for t in self.fleet):
            object.__setattr__(self, "fleet", ",".join(self.fleet))  # ["runner", "runner"]
        if not isinstance(self.fleet, str):
            raise ConfigError("train", "fleet", f"expected robot types, got {self.fleet!r}",
                              'give them as "runner,runner" or ["runner", "runner"]')
        if self.learner not in LEARNERS:
            raise ConfigError("train", "learner", f"unknown learner {self.learner!r}",
                              f"use one of: {', '.join(LEARNERS)}")
        if self.method not in tuple(Method):
            raise ConfigError("train", "method", f"unknown method {self.method!r}",
                              f"use one of: {', '.join(Method)}")
        object.__setattr__(self, "method", Method(self.method))  # the text of a CLI or YAML
        if self.episodes < 1:
            raise ConfigError("train", "episodes", f"must be >= 1, got {self.episodes}")
        if self.seed < 0:
            raise ConfigError("train", "seed", f"must be >= 0, got {self.seed}")
        check_run_seed(self.seed, self.episodes, "train", "seed")
        LEARNERS[self.learner].require_installed("train")
        if self.monitor and not self.method.constrained:
            raise ConfigError("train", "monitor", "the monitor compares the plant with the "
                              "allocation's abstraction, which RL has none of",
                              "use --method amarl or amarl-shield")
        check_encoding(self.encoding, "train")
        if self.encoding != DEFAULT_ENCODING and not self.method.constrained:
            raise ConfigError("train", "encoding", f"RL synthesises no allocation: encoding "
                              f"{self.encoding!r} has nothing to do",
                              "use --method amarl or amarl-shield, or leave --encoding out")

    @property
    def run_name(self) -> str:
        return f"{Path(self.world).stem}__{self.method}__{self.learner}__seed{self.seed}"


def check_encoding(encoding: Any, source: str, field_name: str = "encoding") -> None:
    """Raise a ConfigError naming ``source`` and ``field_name`` unless ``encoding`` is a
    synthesis method (``synthesis.synthesis_encodings()``)."""
    if encoding not in synthesis_encodings():
        raise ConfigError(source, field_name, f"unknown synthesis encoding {encoding!r}"[:120],
                          f"use one of: {', '.join(synthesis_encodings())}")


@dataclass
class TrainResult:
    """What a finished run wrote and its headline figures."""

    out: Path
    episodes: int
    success_rate_last_50: float
    first_success: int | None
    risk_violations: int
    #: ``completed``, or why the run stopped early (``no-safe-allocation``: runtime.json).
    outcome: str = "completed"


def _load_allocation(
    cfg: TrainConfig, plant, out: Path
) -> tuple[dict[str, dict[str, int]], dict[str, Any]]:
    """AMARL's share of the visits per robot (point -> visits), checked against the plant, and
    the allocation as read (copied into the run folder)."""
    if cfg.allocation_file:
        path = Path(cfg.allocation_file)
        data = check_allocation_file(path, plant.world, plant.fleet)
    else:
        from amarl_sim.abstraction.team import TeamCalibrationSettings
        from amarl_sim.experiments.synth import synthesise_plant

        calibration = TeamCalibrationSettings(noise=cfg.noise)
        result = synthesise_plant(plant, out / "synthesis", encoding=cfg.encoding,
                                  calibration=calibration, progress=cfg.progress)
        require_feasible(result, plant.world)  # before any learning: exits 3, as synth does
        data = result.allocation.to_dict()
        path = out / "synthesis" / "allocation.json"
    # A given file was checked against this world and fleet (check_allocation_file); a
    # synthesised one is of them.
    robots = {
        r["robot_id"]: {p: int(r.get("visits", {}).get(p, plant.world.mission.visits_per_point))
                        for p in r["points"]}
        for r in data["robots"]
    }
    if set(robots) != set(plant.fleet.robot_ids):
        raise ConfigError(str(path), "robots", f"robots {sorted(robots)} differ from the fleet's "
                          f"{list(plant.fleet.robot_ids)}", "synthesise for this fleet")
    (out / "allocation.json").write_text(json.dumps(data, indent=2) + "\n")
    return robots, data


def _table_file(cfg: TrainConfig, out: Path) -> Path:
    """The abstraction table of the run's allocation: the one belonging to the given
    allocation file (:func:`table_beside`), or the run's own synthesis's."""
    if cfg.allocation_file:
        return table_beside(cfg.allocation_file)
    return out / "synthesis" / "abstraction.json"


def _load_shield(
    cfg: TrainConfig, plant, out: Path, quotas: dict[str, dict[str, int]], alloc: dict[str, Any]
) -> Shield:
    """The runtime shield: the abstraction table the allocation was verified on (next to the
    allocation file), the risk bound split over the robots by their verified risk, and each
    robot's battery down to the map's minimum."""
    path = _table_file(cfg, out)
    table = check_allocation_table(path, alloc, cfg.allocation_file or path.with_name(
        "allocation.json"))
    if cfg.allocation_file:
        # The run keeps its copy beside its allocation's (allocation.json): the folder holds
        # what its policy needs when it is moved or exported.
        write_text_atomic(out / "abstraction.json", read_text(path))
    shield = shield_for(table, quotas, alloc, plant.world.mission,
                        cfg.allocation_file or str(out / "allocation.json"))
    (out / "shield.json").write_text(json.dumps(shield.describe(), indent=2) + "\n")
    return shield


def shield_for(
    table: AbstractionTable, quotas: dict[str, dict[str, int]], alloc: dict[str, Any],
    mission: Mission, source: str,
) -> Shield:
    """The runtime shield of an allocation: the risk bound split over the robots by their
    verified risk, and each robot's battery down to the map's minimum.

    Args:
        table: the abstraction table the allocation was verified on.
        quotas: each robot's share of the visits (point -> visits).
        alloc: the allocation as ``amarl synth`` wrote it (its robots' ``completed_risk``).
        mission: the world's mission (its risk bound and battery minimum).
        source: where ``alloc`` came from, for the error message.
    """
    verified = {}
    for i, r in enumerate(alloc["robots"]):
        if not isinstance(r.get("completed_risk"), int | float):
            raise ConfigError(
                source, f"robots[{i}].completed_risk", "missing: the shield shares the bound by it",
                "use an allocation written by amarl synth",
            )
        verified[r["robot_id"]] = float(r["completed_risk"])
    return Shield.of_allocation(table, quotas, verified, mission.max_risk, mission.min_battery_pct)


def _resume_point(out: Path) -> tuple[int, dict | None]:
    return read_checkpoint(out)


def run(cfg: TrainConfig, files: PlantFiles | None = None) -> TrainResult:
    """Train one run (see the module docstring); resumes a killed run in the same folder.

    The run holds ``<out>/.lock`` while it writes (``sweep.folder_lock``): a second process
    training into the same folder is refused at once (FolderInUseError) and writes nothing.
    A sweep's lock is on its own folder, above the runs', so its workers take theirs freely.

    Args:
        cfg: the run.
        files: its world and fleet, read already (``plant.read_plant_files`` of ``cfg.world``,
            ``cfg.fleet`` and ``cfg.fleet_file``: the command line reads them before it calls
            this); ``None``: read here, once.
    """
    from amarl_sim.experiments.sweep import folder_lock

    out = Path(cfg.out or Path("runs") / cfg.run_name)
    check_output_dir(out)
    files = files or read_plant_files(cfg.world, cfg.fleet, cfg.fleet_file)
    _check_inputs(cfg, files)
    check_resumable(cfg, out)  # before the lock: a folder this run cannot use gets no lock file
    with folder_lock(out, holder="training run"):
        return _train(cfg, out, files)


def _train(cfg: TrainConfig, out: Path, files: PlantFiles) -> TrainResult:
    """``run`` in its locked folder."""
    from amarl_sim.plant import load_plant

    # Again under the lock: another process may have written the folder since the check.
    cfg_record = check_resumable(cfg, out)
    write_text_atomic(out / "config.json", json.dumps(cfg_record, indent=2) + "\n")

    plant = load_plant(files, progress=cfg.progress)
    method = cfg.method
    allocation = shield = None
    if method.constrained:
        allocation, alloc_data = _load_allocation(cfg, plant, out)
        if method.shielded:
            shield = _load_shield(cfg, plant, out, allocation, alloc_data)
    env = PatrolEnv(plant, allocation=allocation, reward=cfg.reward, shield=shield,
                    noise=cfg.noise)
    alloc = alloc_data if method.constrained else None
    entry = learner_entry(cfg.learner)
    if entry.deep:
        # A network: its own loop on whole episodes (BenchMARL's, or the one its entry
        # brings), the same records and the same monitor and scenario between episodes
        # (docs/deep_marl.md).
        from amarl_sim.experiments.train_deep import train_deep

        trainer = entry.trainer or train_deep
        runtime = trainer(cfg, out, plant, env,
                          lambda start: _runtime(cfg, plant, env, out, start, alloc))
    else:
        runtime = _train_options(cfg, out, plant, env, alloc)
    from amarl_sim.experiments.policy import export

    export(out, out / "policy.json", files)  # the final greedy policy, for amarl play
    from amarl_sim.experiments.report import plot_run, summarise_run

    csv_path = out / "episodes.csv"
    summary = summarise_run(csv_path, plant.world.mission.max_risk)
    plot_run(csv_path, out, plant.world)
    return TrainResult(out, _episodes_done(out), summary["success_rate_last_50"],
                       summary["first_success"], summary["risk_violations"],
                       runtime.outcome if runtime is not None else "completed")


def _train_options(cfg: TrainConfig, out: Path, plant, env: PatrolEnv,
                   alloc: dict[str, Any] | None):
    """A tabular learner's episodes, option by option (:func:`run_episode`), from the run's
    checkpoint on: the records, a checkpoint after each episode, ``learner_state.json``;
    returns the run's monitor and scenario (``_runtime``), or None."""
    agents = list(plant.fleet.robot_ids)
    learner_cfg = {**learner_entry(cfg.learner).mission_defaults(cfg.episodes),
                   **cfg.learner_config}
    learner = make_learner(cfg.learner, agents, len(env.targets), learner_cfg, seed=cfg.seed)
    check_same_learner_settings(out, learner_cfg)
    (out / "learner_config.json").write_text(json.dumps(learner_cfg, indent=2) + "\n")

    start, state = _resume_point(out)
    if state is not None:
        check_observation_version(out, state, start < cfg.episodes)
        learner.load_state_dict(state["learner"])
    if cfg.progress and 0 < start < cfg.episodes:
        say_resuming(cfg.run_name, out, start, cfg.episodes)
    runtime = _runtime(cfg, plant, env, out, start, alloc)
    mission = plant.world.mission
    records = EpisodeRecords(out, start, mission)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=start, desc=cfg.run_name, unit="ep")
    with records:
        recent: list[bool] = []  # successes since this call started, for the progress bar
        for ep in range(start, cfg.episodes):
            if not episode_may_start(runtime, ep):
                break  # no safe allocation left: the team stays home
            t0 = time.perf_counter()
            required = cfg.battery.required_pct(mission.min_battery_pct, ep, cfg.episodes)
            report = run_episode(env, learner, ep, seed=cfg.seed * RUN_SEED_STRIDE + ep,
                                 battery_required_pct=required)
            records.write(ep, report, time.perf_counter() - t0, required)
            _checkpoint(out, ep + 1, learner)
            exit_if_asked(ep + 1)
            recent.append(report["outcome"] == "success")
            if bar is not None:
                bar.update(1)
                low = min(r["battery_left_pct"] for r in report["robots"].values())
                bar.set_postfix(success=f"{sum(recent[-20:]) / len(recent[-20:]):.2f}",
                                risk=f"{report['team_risk']:.3f}", battery=f"{low:.0f}%")
            if runtime is not None and not runtime.after_episode(ep, report):
                break  # no safe allocation left: the team stays home, the run stops
    if bar is not None:
        bar.close()
    env.close()
    if runtime is not None:
        done = _episodes_done(out)
        (out / "runtime.json").write_text(json.dumps(runtime.summary(done), indent=2) + "\n")
    (out / "learner_state.json").write_text(json.dumps(learner.state_dict()) + "\n")
    return runtime


def check_learner_fits(cfg: TrainConfig, files: PlantFiles) -> None:
    """The learner's tables for this world and fleet within its config's limits, checked before
    anything is planned (``Learner.size_problem``: Team-Q's joint table grows as
    ``(points + 1) ** robots``).

    Raises:
        ConfigError: naming the world, the fleet, the table's size and the learners that fit.
    """
    entry = learner_entry(cfg.learner)
    if entry.deep:
        return
    n_robots, n_actions = len(files.fleet.robot_ids), len(files.world.locations)

    def problem_of(name: str) -> tuple[str, str] | None:
        e = learner_entry(name)
        settings = {**e.mission_defaults(cfg.episodes),
                    **(cfg.learner_config if name == cfg.learner else {})}
        return e.learner_class.size_problem(n_robots, n_actions,
                                            learner_config(name, settings))

    problem = problem_of(cfg.learner)
    if problem is None:
        return
    field_name, text = problem
    fitting = [name for name, e in LEARNERS.items()
               if name != cfg.learner and (e.deep or problem_of(name) is None)]
    raise ConfigError(
        "train", "learner",
        f"{entry.title} on world {files.world.name} with the fleet {files.fleet.spec} "
        f"({n_robots} robots, {n_actions - 1} points and the depot): {text}",
        f"fewer robots, or a learner whose tables grow linearly in the robots "
        f"({', '.join(fitting)}); or raise {field_name} in the learner's settings",
    )


def _check_inputs(cfg: TrainConfig, files: PlantFiles) -> None:
    """What the run reads besides its world and fleet (read already), checked against them
    before any planning: the learner's tables, the scenario and the allocation."""
    world, fleet = files.world, files.fleet
    check_learner_fits(cfg, files)
    entry = learner_entry(cfg.learner)
    if entry.deep and entry.trainer is None:
        from amarl_sim.experiments.train_deep import deep_settings

        deep_settings(cfg)  # its settings (plants among them) named before anything is planned
    if cfg.scenario:
        from amarl_sim.runtime.scenarios import parse_scenario

        parse_scenario(cfg.scenario, world, fleet, cfg.episodes)
    if not cfg.method.constrained or not cfg.allocation_file:
        return
    allocation = check_allocation_file(cfg.allocation_file, world, fleet)
    made_by = (allocation.get("provenance") or {}).get("encoding")
    if cfg.encoding != DEFAULT_ENCODING and made_by != cfg.encoding:
        made = f"synthesised with {made_by!r}" if made_by else "of no recorded encoding"
        raise ConfigError(cfg.allocation_file, "provenance.encoding",
                          f"the allocation is {made}, the run's encoding is {cfg.encoding!r}",
                          "give the encoding it was made with, or leave --allocation out to "
                          "synthesise one")
    table = table_beside(cfg.allocation_file)
    for needed, what in ((cfg.monitor, "the monitor"), (cfg.method.shielded, "the shield")):
        if needed:
            check_allocation_table(table, allocation, cfg.allocation_file, what)


def settings_record(cfg: TrainConfig) -> dict[str, Any]:
    """What ``config.json`` records of a run: its settings, and no path of its own, so that
    the folder can be moved (or resumed on another node) and still resume.

    The folder is where the file is (``out`` is not recorded). A given allocation is recorded
    as the copy the run keeps (``allocation.json``, beside ``config.json``) with the digest
    of its content: the same allocation at another path resumes, another allocation is
    refused.
    """
    record = asdict(cfg)
    for key in ("progress", "out"):
        record.pop(key)
    if record["encoding"] == DEFAULT_ENCODING:
        # recorded only when another: a record made before the setting stays as it was
        record.pop("encoding")
    if cfg.allocation_file:
        data = read_json_file(Path(cfg.allocation_file), "allocation")
        record["allocation_file"] = "allocation.json"
        record["allocation_sha256"] = allocation_digest(data)
    return record


def allocation_digest(data: Any) -> str:
    """SHA-256 of an allocation's content (key order and layout do not count)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


#: Settings that ``config.json`` gained later, with the value a run made before them had.
_ADDED_SETTINGS = {"monitor": False, "scenario": None}


def _upgrade_record(old: dict[str, Any], out: Path, new: dict[str, Any]) -> dict[str, Any]:
    """A ``config.json`` of an earlier version, in today's terms: before runtime assurance it
    had no ``monitor`` or ``scenario`` (both off); before runs were movable it held ``out`` and
    the allocation's path, and the allocation is now compared by the copy the run kept."""
    old = {**{k: v for k, v in _ADDED_SETTINGS.items() if k not in old}, **old}
    if "out" not in old:
        return old
    old.pop("out")
    if old.get("allocation_file") not in (None, "allocation.json"):
        old["allocation_file"] = "allocation.json"
        copy = out / "allocation.json"
        # No copy: the run stopped before it was masked to any allocation.
        old["allocation_sha256"] = (allocation_digest(read_json_file(copy, "allocation"))
                                    if copy.exists() else new.get("allocation_sha256"))
    return old


def check_resumable(
    cfg: TrainConfig, out: Path | None = None, allocation_pending: bool = False
) -> dict[str, Any]:
    """Check that ``out`` holds nothing but this run (a training run's folder, same settings,
    a checkpoint this program wrote); returns the record for ``config.json``. Cheap: sweeps
    call it for every run before any worker starts.

    Args:
        cfg: the run.
        out: its folder (default: ``cfg.out``, or ``runs/<run name>``).
        allocation_pending: ``cfg.allocation_file`` is yet to be synthesised (a sweep checks
            its runs before it synthesises): every setting is compared but the allocation's
            digest, and the record returned is for the check only, not for ``config.json``.

    Raises:
        ConfigError: naming the folder or file that differs or cannot be read.
    """
    out = Path(out or cfg.out or Path("runs") / cfg.run_name)
    if allocation_pending and cfg.allocation_file:
        record = settings_record(replace(cfg, allocation_file=None))
        record["allocation_file"] = "allocation.json"

        def upgrade(old: dict[str, Any]) -> dict[str, Any]:
            old = _upgrade_record(old, out, record)
            old.pop("allocation_sha256", None)
            return old
    else:
        record = settings_record(cfg)

        def upgrade(old: dict[str, Any]) -> dict[str, Any]:
            return _upgrade_record(old, out, record)

    check_same_settings(out / "config.json", record, upgrade=upgrade)
    read_checkpoint(out)
    return record


def _runtime(cfg: TrainConfig, plant, env: PatrolEnv, out: Path, start: int, alloc):
    """The scenario and the monitor of a run (``amarl_sim.runtime``), or None."""
    if not cfg.monitor and not cfg.scenario:
        return None
    from amarl_sim.runtime.assurance import from_run

    return from_run(cfg.scenario, cfg.monitor, env, plant, out, _table_file(cfg, out), alloc,
                    cfg.episodes, start, cfg.encoding,
                    Path(cfg.allocation_file) if cfg.allocation_file else None)


def _episodes_done(out: Path) -> int:
    return read_checkpoint(out)[0]


def _checkpoint(out: Path, episodes_done: int, learner) -> None:
    state = {"episodes_done": episodes_done, "observation_version": OBSERVATION_VERSION,
             "learner": learner.state_dict()}
    write_text_atomic(out / "checkpoint.json", json.dumps(state))


def option_mask(env: PatrolEnv, agent_obs: dict) -> np.ndarray:
    """The targets part of a robot's action mask, as the learners take it (their actions are
    the targets; the env's no-op is for robots that do not decide)."""
    return agent_obs["action_mask"][: env.noop_action].astype(bool)


def run_episode(env: PatrolEnv, learner, episode: int, seed: int,
                battery_required_pct: float, explore: bool = True) -> dict:
    """One mission: decisions as options end, SMDP updates of the learner."""
    learner.begin_episode(episode)
    obs, infos = env.reset(seed=seed, options={"battery_required_pct": battery_required_pct})
    # States as tuples of Python ints: tolist() makes the ints int() of each entry would.
    joint = tuple(env.state().tolist())
    pending: dict[str, tuple] = {}  # agent -> (state, action, mask, joint state, reward so far)
    actions = {}
    # At the end every mask is the no-op's alone; a terminal transition bootstraps from
    # nothing, and the learners only check that its mask allows some target.
    any_target = np.ones(env.noop_action, dtype=bool)
    for a in sorted(env.agents):
        s = tuple(obs[a]["observation"].tolist())
        mask = option_mask(env, obs[a])
        act = (
            learner.act(a, s, mask, joint_state=joint)
            if explore
            else learner.greedy(a, s, mask, joint)
        )
        actions[a] = act
        pending[a] = (s, act, mask, joint, 0.0, 0.0)
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step(actions)
        done = any(terms.values()) or any(truncs.values())
        joint = tuple(env.state().tolist())
        for a, r in rewards.items():
            s, act, mask, j0, acc, dur = pending[a]
            pending[a] = (s, act, mask, j0, acc + r, dur + infos[a]["duration_s"])
        ready = (
            sorted(a for a in infos if infos[a]["needs_action"]) if not done else sorted(pending)
        )
        # All transitions of this instant first, then the new decisions (Team-Q needs it).
        for a in ready:
            s, act, mask, j0, acc, dur = pending[a]
            s2 = tuple(obs[a]["observation"].tolist())
            mask2 = any_target if done else option_mask(env, obs[a])
            learner.observe(a, s, act, acc, s2, mask2, bool(terms[a]), max(dur, 1e-6), mask=mask,
                            joint_state=j0, next_joint_state=joint)
        if done:
            break
        actions = {}
        for a in ready:
            s2 = tuple(obs[a]["observation"].tolist())
            mask2 = option_mask(env, obs[a])
            act = (learner.act(a, s2, mask2, joint_state=joint) if explore
                   else learner.greedy(a, s2, mask2, joint))
            actions[a] = act
            pending[a] = (s2, act, mask2, joint, 0.0, 0.0)
    return env.episode_report()
