"""Deep MARL under AMARL (the ``[marl]`` extra): BenchMARL's MAPPO, IPPO and QMIX on the patrol
task, behind the mask and the shield; the same records, resume and policy files as a table."""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from amarl_sim.env import PatrolEnv
from amarl_sim.experiments import play, train
from amarl_sim.experiments import train_deep as deep_loop
from amarl_sim.experiments.train import CSV_FIELDS, OPTION_FIELDS, TrainConfig
from amarl_sim.learners import LEARNERS, LearnerEntry, learner_config
from amarl_sim.learners.deep.learner import DeepLearner, GreedyActor, patrol_specs
from amarl_sim.learners.deep.task import (
    GROUP,
    PatrolEnvFactory,
    PatrolTask,
    PatrolTorchEnv,
    state_size,
)

ALLOCATION_C = {"robot_0": ["p1", "p4"], "robot_1": ["p2", "p3"]}
DEEP = sorted(name for name, entry in LEARNERS.items() if entry.deep)


def _allocation_file(tmp_path: Path, plant) -> Path:
    data = {
        "robots": [{"robot_id": rid, "points": pts} for rid, pts in ALLOCATION_C.items()],
        "provenance": {"world_hash": plant.world.hash, "fleet_hash": plant.fleet.hash},
    }
    f = tmp_path / "allocation.json"
    f.write_text(json.dumps(data))
    return f


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]


def _specs(env: PatrolEnv) -> dict:
    nvec = env.observation_space(env.possible_agents[0])["observation"].nvec
    return patrol_specs(nvec, len(env.targets), len(env.possible_agents), state_size(env))


@pytest.fixture(scope="module")
def wrapped(plant_c):
    penv = PatrolEnv(plant_c, allocation=ALLOCATION_C)
    env = PatrolTorchEnv(penv)
    yield penv, env
    env.close()


def test_the_task_exposes_the_mask_to_benchmarl(wrapped) -> None:
    penv, env = wrapped
    task = PatrolTask("C", {"make_env": None})
    mask_spec = task.action_mask_spec(env)
    assert mask_spec is not None
    assert list(mask_spec.keys(True, True)) == [(GROUP, "action_mask")]
    assert mask_spec[GROUP, "action_mask"].shape == (2, penv.noop_action + 1)
    assert mask_spec[GROUP, "action_mask"].dtype == torch.bool
    assert list(task.observation_spec(env).keys(True, True)) == [(GROUP, "observation",
                                                                   "observation")]
    assert task.action_spec(env)[GROUP, "action"].space.n == penv.noop_action + 1
    # The specs a saved actor is rebuilt from are the task's.
    specs = _specs(penv)
    assert specs["observation"] == task.observation_spec(env)
    assert specs["action_mask"] == mask_spec
    assert specs["action"] == task.action_spec(env)
    assert specs["state"] == task.state_spec(env)
    # Each algorithm reads the mask: a masked categorical, or a masked argmax and exploration.
    for name in DEEP:
        lrn = DeepLearner(name, learner_config(name), specs, penv.possible_agents, 10)
        assert (GROUP, "action_mask") in lrn.policy.in_keys, name
        masked = [getattr(m, "distribution_class", None) for m in lrn.policy.modules()]
        keys = [getattr(m, "action_mask_key", None) for m in lrn.policy.modules()]
        assert (any(c is not None and c.__name__ == "MaskedCategorical" for c in masked)
                or (GROUP, "action_mask") in keys), name


def test_the_task_runs_in_benchmarls_own_experiment(plant_c, tmp_path: Path) -> None:
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    # The env raises on any masked action: BenchMARL's collector acts within the mask.
    task = PatrolTask("C", {"make_env": PatrolEnvFactory(plant_c, ALLOCATION_C)})
    cfg = ExperimentConfig.get_from_yaml()
    cfg.loggers, cfg.evaluation, cfg.render, cfg.create_json = [], False, False, False
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    cfg.prefer_continuous_actions, cfg.checkpoint_at_end = False, False
    cfg.on_policy_collected_frames_per_batch, cfg.on_policy_n_envs_per_worker = 24, 1
    cfg.on_policy_minibatch_size, cfg.on_policy_n_minibatch_iters = 12, 1
    cfg.max_n_frames, cfg.save_folder = 48, str(tmp_path)
    torch.manual_seed(0)
    exp = Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(),
                     model_config=MlpConfig.get_from_yaml(), seed=0, config=cfg)
    assert exp.action_mask_spec is not None
    exp.run()
    assert exp.total_frames == 48


def test_every_robot_stays_in_the_env_until_the_episode_ends(wrapped) -> None:
    # torchrl 0.11's wrapper fills the masks of agents that left with ones (fixed in 0.13):
    # no robot leaves before the end, and the end's masks are the env's, the no-op alone.
    penv, env = wrapped
    torch.manual_seed(1)
    td = env.reset(seed=3)
    noop = penv.noop_action
    for _ in range(200):
        assert bool(td[GROUP, "mask"].all())
        for k, rid in enumerate(penv.possible_agents):
            assert td[GROUP, "action_mask"][k].int().tolist() == penv._offered[rid].tolist()
        td = env.step(env.rand_action(td))
        if bool(td["next", "done"].all()):
            break
        assert penv.agents == penv.possible_agents
        td = td["next"]
    else:
        pytest.fail("the episode did not end in 200 steps")
    final = td["next", GROUP, "action_mask"]
    assert penv.agents == []
    assert final.int().tolist() == [[int(a == noop) for a in range(noop + 1)]] * 2


@pytest.fixture(scope="module")
def learners(wrapped):
    penv, _ = wrapped
    specs = _specs(penv)
    return {name: DeepLearner(name, learner_config(name), specs, penv.possible_agents, 10)
            for name in DEEP}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), data=st.data())
def test_a_masked_action_is_never_taken(learners, seed: int, data) -> None:
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    name = data.draw(st.sampled_from(DEEP))
    lrn = learners[name]
    n_actions, width = 6, 26  # Map C: the depot, p1..p4, the no-op; a 26-entry one-hot
    masks = np.array(data.draw(st.lists(
        st.lists(st.booleans(), min_size=n_actions, max_size=n_actions).filter(any),
        min_size=2, max_size=2)))
    gen = torch.Generator().manual_seed(seed)
    obs = (torch.rand(2, width, generator=gen) < 0.3).float()
    torch.manual_seed(seed)
    if lrn._explore is not None:
        lrn._explore.eps.fill_(data.draw(st.sampled_from([0.0, 0.5, 1.0])))
    td = TensorDict({GROUP: TensorDict({
        "observation": TensorDict({"observation": obs}, batch_size=(2,)),
        "action_mask": torch.as_tensor(masks)}, batch_size=(2,))}, batch_size=())
    for kind in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with torch.no_grad(), set_exploration_type(kind):
            out = lrn.policy(td.clone())
        actions = out[GROUP, "action"].tolist()
        assert all(masks[k, a] for k, a in enumerate(actions)), (name, kind, actions, masks)


@pytest.mark.parametrize("name", DEEP)
def test_the_saved_actor_decides_as_the_trained_one(learners, wrapped, name) -> None:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    penv, env = wrapped
    nvec = penv.observation_space("robot_0")["observation"].nvec
    lrn = learners[name]
    actor = GreedyActor.from_state(name, learner_config(name), penv.possible_agents,
                                   len(penv.targets), lrn.policy_state(nvec, state_size(penv)))
    for seed in range(3):  # the first decisions of three missions: every robot decides
        td = env.reset(seed=seed)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            team = lrn.actor(td.clone())[GROUP, "action"].tolist()
        for k, rid in enumerate(penv.possible_agents):
            obs = penv._obs(rid)
            mask = obs["action_mask"][: penv.noop_action].astype(bool)
            assert actor.greedy(rid, obs["observation"].tolist(), mask) == team[k]
    rng = np.random.default_rng(0)
    for _ in range(20):
        state = [int(rng.integers(0, n)) for n in nvec]
        mask = rng.random(len(penv.targets)) < 0.5
        if not mask.any():
            mask[0] = True
        assert mask[actor.greedy("robot_1", state, mask)]


#: The shielded runs' settings: updates within their six episodes.
SHORT = {"mappo": {}, "ippo": {"episodes_per_batch": 2}, "qmix": {"batch_size": 16}}


@pytest.fixture(scope="module")
def shielded_runs(tmp_path_factory, plant_c):
    from amarl_sim.cli import main

    out = tmp_path_factory.mktemp("deep_shield")
    # MAPPO as a user runs it, on the command line (its defaults: an update after 4 episodes).
    assert main(["train", "C", "--learner", "mappo", "--method", "amarl-shield", "--episodes",
                 "6", "--seed", "0", "--out", str(out / "mappo")]) == 0
    runs = {"mappo": out / "mappo"}
    for name in ("ippo", "qmix"):
        cfg = TrainConfig(world="C", learner=name, method="amarl-shield", episodes=6, seed=0,
                          out=str(out / name), progress=False, learner_config=SHORT[name])
        runs[name] = Path(train.run(cfg).out)
    return runs


@pytest.mark.parametrize("name", DEEP)
def test_a_short_shielded_run_on_map_c_stays_under_the_bound(shielded_runs, name) -> None:
    out = shielded_runs[name]
    with (out / "episodes.csv").open(newline="") as f:
        assert next(csv.reader(f)) == CSV_FIELDS
    with (out / "options.csv").open(newline="") as f:
        assert next(csv.reader(f)) == OPTION_FIELDS
    rows = _rows(out / "episodes.csv")
    assert len(rows) == 6 * 2
    assert all(float(r["team_risk"]) <= 0.1 for r in rows)
    assert all(r["risk_violation"] == "0" for r in rows)
    assert {r["outcome"] for r in rows} <= {"success", "failure", "stopped"}
    assert _rows(out / "options.csv")
    resolved = learner_config(name, json.loads((out / "learner_config.json").read_text()))
    assert resolved == learner_config(name, SHORT[name])
    assert json.loads((out / "learner_state.json").read_text())["updates"] > 0


@pytest.mark.parametrize("name", DEEP)
def test_a_saved_deep_policy_plays(shielded_runs, name) -> None:
    out = shielded_runs[name]
    data = json.loads((out / "policy.json").read_text())
    assert data["learner"]["name"] == name and data["method"] == "amarl-shield"
    assert data["learner"]["state"]["weights"] and data["learner"]["config"]
    alloc = json.loads((out / "allocation.json").read_text())
    assert data["world"]["hash"] == alloc["provenance"]["world_hash"]
    report = play.run(play.PlayConfig(policy=str(out / "policy.json"), episodes=1,
                                      progress=False))
    assert report["learner"] == name
    assert report["summary"]["risk_violations"] == 0
    assert report["episodes"][0]["outcome"] in ("success", "failure", "stopped")


@pytest.mark.parametrize("name", DEEP)
def test_same_seed_same_records_and_a_killed_run_resumes_to_them(tmp_path: Path, plant_c,
                                                                 monkeypatch, name) -> None:
    allocation = str(_allocation_file(tmp_path, plant_c))
    # Updates before the kill, and (on-policy) an episode collected but not learned from yet.
    settings = {"episodes_per_batch": 2} if name != "qmix" else {"batch_size": 8}

    def cfg(folder: str) -> TrainConfig:
        return TrainConfig(world="C", learner=name, method="amarl", episodes=5, seed=2,
                           out=str(tmp_path / folder), progress=False,
                           allocation_file=allocation, learner_config=settings)

    whole = [Path(train.run(cfg(f)).out) for f in ("a", "b")]
    real = deep_loop._save_checkpoint

    def dying(out, episodes_done, state):
        real(out, episodes_done, state)
        if episodes_done == 3:
            raise KeyboardInterrupt  # killed after the third episode

    monkeypatch.setattr(deep_loop, "_save_checkpoint", dying)
    with pytest.raises(KeyboardInterrupt):
        train.run(cfg("killed"))
    monkeypatch.setattr(deep_loop, "_save_checkpoint", real)
    assert len(_rows(tmp_path / "killed" / "episodes.csv")) == 3 * 2
    resumed = Path(train.run(cfg("killed")).out)
    for f in ("episodes.csv", "options.csv"):
        assert _rows(whole[0] / f) == _rows(whole[1] / f) == _rows(resumed / f), f
    weights = [json.loads((d / "learner_state.json").read_text()) for d in (*whole, resumed)]
    assert weights[0] == weights[1] == weights[2]
    assert weights[0]["updates"] > 0
    if name == "qmix":
        # The replay memory is kept beside the state, one file per episode written once: the
        # state stays small, where holding the memory it was its whole storage (16.8 MB for
        # 20,000 frames) at every episode.
        memory = sorted(p.name for p in (resumed / deep_loop.MEMORY_DIR).iterdir())
        assert memory == [f"{e:06d}.pt" for e in range(5)]
        assert all((resumed / f).stat().st_size < 1_000_000 for f in deep_loop.STATE_FILES)


def test_the_default_install_imports_no_torch_and_the_deep_learners_no_torchvision() -> None:
    code = (
        "import sys\n"
        "import amarl_sim.cli, amarl_sim.experiments.train, amarl_sim.experiments.play\n"
        "import amarl_sim.learners.deep\n"
        "from amarl_sim.learners import LEARNERS\n"
        "assert [n for n, e in LEARNERS.items() if e.deep] == ['mappo', 'ippo', 'qmix']\n"
        "assert 'torch' not in sys.modules, 'torch imported without a deep learner'\n"
        "import amarl_sim.experiments.train_deep, amarl_sim.learners.deep.learner\n"
        "assert 'torch' in sys.modules\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'torchvision')\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_kill_between_the_two_checkpoint_writes_leaves_the_named_state(tmp_path: Path) -> None:
    deep_loop._save_checkpoint(tmp_path, 3, {"episode": 3})
    named = json.loads((tmp_path / "checkpoint.json").read_text())
    # The next episode's torch state is written, then the process dies before the JSON.
    other = tmp_path / deep_loop.STATE_FILES[4 % 2]
    torch.save({"episode": 4}, other)
    assert other.name != named["learner"]["file"]
    assert deep_loop._torch_state(tmp_path, named) == {"episode": 3}
    (tmp_path / named["learner"]["file"]).write_bytes(b"damaged")
    with pytest.raises(ValueError, match="sha256"):
        deep_loop._torch_state(tmp_path, named)


def test_a_qmix_state_that_held_its_whole_memory_still_loads(learners, wrapped) -> None:
    # A checkpoint written before the memory was kept beside it: the run goes on from it, and
    # keeps writing the whole memory into its state to its end (so that it resumes alike).
    penv, env = wrapped
    lrn = learners["qmix"]
    lrn.end_episode(lrn.collect(env, seed=3, battery_required_pct=0.0))
    old = {**lrn.state_dict(), "buffer": lrn.buffer.state_dict(), "memory_episodes": 0}
    fresh = DeepLearner("qmix", lrn.settings, _specs(penv), penv.possible_agents, 10)
    fresh.load_state_dict(old)
    assert len(fresh.buffer) == len(lrn.buffer) and not fresh.memory_apart
    assert fresh.state_dict()["buffer"] is not None
    with pytest.raises(ValueError, match="goes with 1 episodes of replay memory, 0 given"):
        DeepLearner("qmix", lrn.settings, _specs(penv), penv.possible_agents, 10
                    ).load_state_dict(lrn.state_dict())


def test_the_fast_qmix_step_is_torchrls_loss_and_target_update_bit_for_bit(wrapped) -> None:
    # The step the runs take (no tensordicts between the tensor operations) against TorchRL's
    # QMixerLoss, TD(0) and SoftUpdate on the same replay memory and the same draws: every
    # loss, weight, target weight and Adam moment equal, episode after episode (a terminal
    # frame, masks, SMDP discounts and the minibatch draw all in it).
    import dataclasses

    penv, env = wrapped
    settings = dataclasses.replace(learner_config("qmix"), batch_size=16, updates_per_episode=5)
    pair = []
    for fast in (True, False):
        torch.manual_seed(11)
        lrn = DeepLearner("qmix", settings, _specs(penv), penv.possible_agents, 10)
        lrn.fast_qmix = fast
        pair.append(lrn)
    fast, slow = pair
    for episode in range(4):
        fast.begin_episode(episode)
        frames = fast.collect(env, seed=episode, battery_required_pct=0.0)
        assert bool(frames["next", "terminated"].any())
        for lrn in pair:
            torch.manual_seed(100 + episode)
            lrn.end_episode(frames.clone())
        assert fast.updates == slow.updates
        for (key, a), b in zip(fast.loss.state_dict().items(), slow.loss.state_dict().values(),
                               strict=True):
            assert (torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b), key
        moments = [(fast.optimizers["loss"].state[p], slow.optimizers["loss"].state[q])
                   for p, q in zip(fast.loss.parameters(), slow.loss.parameters(), strict=True)]
        assert all(a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
                   for a, b in moments)
    assert fast.updates >= 10
    # and it learned: the weights moved from where both began
    torch.manual_seed(11)
    begun = DeepLearner("qmix", settings, _specs(penv), penv.possible_agents, 10)
    assert not torch.equal(begun.loss.state_dict()["local_value_network_params.module.0.mlp."
                                                   "params.0.weight"],
                           fast.loss.state_dict()["local_value_network_params.module.0.mlp."
                                                  "params.0.weight"])


def test_steps_discount_by_their_simulated_seconds(learners, wrapped) -> None:
    penv, env = wrapped
    lrn = learners["mappo"]
    episode = lrn.collect(env, seed=5, battery_required_pct=0.0)
    units = episode["steps_to_next_obs"].flatten()
    unit_s = lrn.settings.time_unit_s
    assert float(units.sum()) * unit_s == pytest.approx(penv.episode_report()["sim_time_s"])
    assert torch.equal(episode[GROUP, "steps_to_next_obs"][:, 0, 0], units)
    # GAE raises gamma to them: with every step one unit long the advantages differ.
    one_unit = episode.clone()
    one_unit[GROUP, "steps_to_next_obs"].fill_(1.0)
    smdp = lrn._processed(episode.clone())[GROUP, "advantage"]
    assert not torch.allclose(smdp, lrn._processed(one_unit)[GROUP, "advantage"])


def test_the_deep_learners_are_entries_of_the_one_registry() -> None:
    from amarl_sim.cli import build_parser
    from amarl_sim.learners import learner_title, make_learner

    for name, title in (("mappo", "MAPPO"), ("ippo", "IPPO"), ("qmix", "QMIX")):
        entry = LEARNERS[name]
        assert entry.deep and entry.extra == "marl" and entry.learner_class.name == name
        assert learner_title(name) == title  # reports and figures
        player = make_learner(name, ["robot_0", "robot_1"], 5, {"lr": 1e-3})
        assert isinstance(player, entry.learner_class) and player.config.lr == 1e-3
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    action = next(a for a in sub.choices["train"]._actions if "--learner" in a.option_strings)
    assert action.metavar == "{iql,team_q,wolf_phc,mappo,ippo,qmix}"  # the command line's
    assert action.help.endswith("; mappo, ippo, qmix: the [marl] extra")
    for command in ("reproduce", "paper"):  # and the grids' --learners
        many = next(a for a in sub.choices[command]._actions if "--learners" in a.option_strings)
        assert many.help.endswith("; mappo, ippo, qmix: the [marl] extra")


def test_an_unknown_learner_is_a_named_error() -> None:
    from amarl_sim.util.errors import ConfigError

    with pytest.raises(ConfigError, match="mappo, ippo, qmix"):
        TrainConfig(world="C", learner="vdn")


@pytest.fixture(scope="module")
def synth_c(tmp_path_factory, plant_c) -> Path:
    """Map C's team-calibrated table and allocation (what the monitor compares against)."""
    from amarl_sim.experiments.synth import synthesise_plant

    out = tmp_path_factory.mktemp("synth_c")
    synthesise_plant(plant_c, out, battery_resolution_pct=0.1)
    return out / "allocation.json"


def _lines(path: Path, drop: tuple[str, ...] = ("seconds", "cpu_seconds")) -> list[dict]:
    return [{k: v for k, v in json.loads(x).items() if k not in drop}
            for x in path.read_text().splitlines()]


def test_a_deep_learner_with_the_monitor_alarms_re_synthesises_and_resumes(
    tmp_path: Path, synth_c: Path
) -> None:
    # QMIX under AMARL-shield, the north valve doubled from episode 1: the monitor alarms
    # between episodes as it does for a table, and the re-synthesis changes the masks the
    # network is given. Killed after episode 3 was written and before the monitor saw it, the
    # same command replays the monitor and resumes to the records of a run never killed.
    import os

    from amarl_sim.cli import main

    args = ["train", "C", "--learner", "qmix", "--method", "amarl-shield", "--monitor",
            "--scenario", "source-x2:valve_north@1", "--episodes", "4", "--seed", "0",
            "--allocation", str(synth_c)]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main([*args, "--out", str(whole)]) == 0
    summary = json.loads((whole / "runtime.json").read_text())
    assert summary["alarms"] and summary["false_alarms"] == 0 and summary["resyntheses"] >= 1
    first = _lines(whole / "allocations.jsonl")[0]
    assert 1 <= first["episode"] < 3 and first["legs_changed"]
    monitor = list(csv.DictReader((whole / "monitor.csv").open()))
    assert any(r["verdict"] == "alarm" and int(r["episode"]) == first["episode"]
               for r in monitor)
    env = {**os.environ, train.TEST_EXIT_AFTER_EPISODE: "3",
           train.TEST_EXIT_MARKER: str(tmp_path / "died")}
    code = ("from amarl_sim.cli import main; "
            f"raise SystemExit(main({[*args, '--out', str(killed)]!r}))")
    died = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True)
    assert died.returncode == train.TEST_EXIT_STATUS, died.stderr.decode()[-2000:]
    assert main([*args, "--out", str(killed)]) == 0
    for name in ("episodes.csv", "options.csv", "monitor.csv"):
        assert _rows(killed / name) == _rows(whole / name), name
    assert _lines(killed / "allocations.jsonl") == _lines(whole / "allocations.jsonl")
    assert (killed / "learner_state.json").read_text() == (whole / "learner_state.json").read_text()
    resumed = json.loads((killed / "runtime.json").read_text())
    for key in ("alarms", "resyntheses", "outcome", "legs_flagged"):
        assert resumed[key] == summary[key], key


def test_a_process_that_dies_mid_run_resumes_to_the_same_records(tmp_path: Path,
                                                                 plant_c) -> None:
    # QMIX, whose replay memory must come back too; the process exits hard after episode 3
    # (os._exit, no cleanup: what SIGKILL leaves).
    import os

    allocation = str(_allocation_file(tmp_path, plant_c))
    args = ["train", "C", "--learner", "qmix", "--method", "amarl", "--episodes", "5",
            "--seed", "4", "--allocation", allocation]
    env = {**os.environ, train.TEST_EXIT_AFTER_EPISODE: "3",
           train.TEST_EXIT_MARKER: str(tmp_path / "died")}
    code = f"from amarl_sim.cli import main; raise SystemExit(main({args + ['--out', str(tmp_path / 'killed')]!r}))"
    died = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True)
    assert died.returncode == train.TEST_EXIT_STATUS, died.stderr.decode()[-2000:]
    assert len(_rows(tmp_path / "killed" / "episodes.csv")) == 3 * 2
    from amarl_sim.cli import main

    assert main([*args, "--out", str(tmp_path / "killed")]) == 0
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    for f in ("episodes.csv", "options.csv", "learner_state.json"):
        if f.endswith(".csv"):
            assert _rows(tmp_path / "killed" / f) == _rows(tmp_path / "whole" / f), f
        else:
            assert (tmp_path / "killed" / f).read_text() == (tmp_path / "whole" / f).read_text()


def test_without_the_marl_extra_a_deep_learner_is_a_named_error(monkeypatch, shielded_runs) -> None:
    from amarl_sim.util.errors import ConfigError

    def missing(entry: LearnerEntry) -> list[str]:
        return ["torch", "benchmarl"] if entry.requires else []

    monkeypatch.setattr(LearnerEntry, "missing_modules", missing)
    with pytest.raises(ConfigError, match=r"ippo \(IPPO\) needs the \[marl\] extra \(not "
                       r"installed: torch, benchmarl\)"):
        TrainConfig(world="C", learner="ippo")
    TrainConfig(world="C", learner="iql")  # a table needs nothing of it
    policy = shielded_runs["mappo"] / "policy.json"
    with pytest.raises(ConfigError, match=r"policy.json: learner: mappo \(MAPPO\) needs the "
                       r"\[marl\] extra"):
        play.run(play.PlayConfig(policy=str(policy), episodes=1, progress=False))


@pytest.mark.parametrize("make, message", [
    (lambda: learner_config("mappo", {"lr": 0}), "DeepPpoConfig.lr must be > 0, got 0"),
    (lambda: learner_config("ippo", {"lmbda": 1.5}), r"DeepPpoConfig.lmbda must be in \[0, 1\]"),
    (lambda: learner_config("qmix", {"buffer_frames": -1}), "DeepQmixConfig.buffer_frames must"),
    (lambda: learner_config("qmix", {"epsilon_end": 2}), "DeepQmixConfig.epsilon_end must be in"),
])
def test_a_deep_learner_s_bad_setting_is_named(make, message) -> None:
    with pytest.raises(ValueError, match=message):
        make()
    assert learner_config("qmix", {"hidden_sizes": [32.0, 16]}).hidden_sizes == (32, 16)


# -- several plants feeding one on-policy learner -------------------------------------------

#: MAPPO with an update every 2 episodes: over 5 episodes, two updates and an episode left.
PLANTS_RUN = {"episodes_per_batch": 2}


def _plants_cfg(tmp: Path, allocation: str, folder: str, **settings) -> TrainConfig:
    return TrainConfig(world="C", learner="mappo", method="amarl", episodes=5, seed=1,
                       out=str(tmp / folder), progress=False, allocation_file=allocation,
                       learner_config={**PLANTS_RUN, **settings})


@pytest.fixture(scope="module")
def plant_runs(tmp_path_factory, plant_c) -> dict[str, Path]:
    """The same MAPPO run collected by one plant (its episodes' own streams) and by two."""
    tmp = tmp_path_factory.mktemp("plants")
    allocation = str(_allocation_file(tmp, plant_c))
    runs = {"one": _plants_cfg(tmp, allocation, "one", episode_streams=True),
            "two": _plants_cfg(tmp, allocation, "two", plants=2)}
    return {"allocation": Path(allocation),
            **{k: Path(train.run(cfg).out) for k, cfg in runs.items()}}


def _policy_weights(run: Path) -> dict:
    return json.loads((run / "policy.json").read_text())["learner"]["state"]


def test_two_plants_give_the_records_checkpoints_and_policy_of_one(plant_runs) -> None:
    one, two = plant_runs["one"], plant_runs["two"]
    for f in ("episodes.csv", "options.csv"):
        assert _rows(one / f) == _rows(two / f), f
    assert len(_rows(two / "episodes.csv")) == 5 * 2
    # The learning state byte for byte: the last checkpoint (an episode pending, two updates).
    assert (one / "checkpoint.json").read_bytes() == (two / "checkpoint.json").read_bytes()
    for f in deep_loop.STATE_FILES:
        assert (one / f).read_bytes() == (two / f).read_bytes(), f
    state = torch.load(two / deep_loop.STATE_FILES[5 % 2], weights_only=False)
    assert state["updates"] > 0 and len(state["pending"]) == 1
    assert (one / "learner_state.json").read_bytes() == (two / "learner_state.json").read_bytes()
    assert _policy_weights(one) == _policy_weights(two)
    assert json.loads((two / "learner_config.json").read_text())["plants"] == 2


def test_episode_streams_do_not_change_the_default_run(tmp_path: Path, plant_runs) -> None:
    from amarl_sim.learners.deep.config import DeepPpoConfig, settings_record

    # A run of the defaults writes the learner_config.json of runs made before plants existed.
    assert "plants" not in settings_record(DeepPpoConfig())
    assert "episode_streams" not in settings_record(DeepPpoConfig())
    assert settings_record(DeepPpoConfig(plants=2))["episode_streams"] is True
    # The streams seed each episode apart and put torch's own stream back as it was.
    from amarl_sim.learners.deep.plants import episode_stream

    torch.manual_seed(7)
    before = torch.get_rng_state()
    with episode_stream(100003):
        first = torch.rand(3)
    assert torch.equal(torch.get_rng_state(), before)
    with episode_stream(100003):
        assert torch.equal(torch.rand(3), first)


def test_a_two_plant_run_killed_mid_batch_resumes_to_the_same_records(tmp_path: Path,
                                                                        plant_runs) -> None:
    # The process exits hard after its third episode (os._exit: what SIGKILL leaves), with
    # episode 2 learned from by no update yet and episode 3 collected by the other plant but
    # not written; the same run then resumes inside the local backend's process pool (the
    # one `amarl reproduce` runs its runs in), which starts the plants' processes too.
    import os

    from amarl_sim.experiments.backends import run_tasks

    cfg = _plants_cfg(tmp_path, str(plant_runs["allocation"]), "killed", plants=2)
    env = {**os.environ, train.TEST_EXIT_AFTER_EPISODE: "3",
           train.TEST_EXIT_MARKER: str(tmp_path / "died")}
    code = ("from amarl_sim.experiments import train\n"
            "from amarl_sim.experiments.train import TrainConfig\n"
            f"train.run(TrainConfig(world='C', learner='mappo', method='amarl', episodes=5, "
            f"seed=1, out={cfg.out!r}, progress=False, allocation_file={cfg.allocation_file!r}, "
            f"learner_config={cfg.learner_config!r}))\n")
    died = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True)
    assert died.returncode == train.TEST_EXIT_STATUS, died.stderr.decode()[-2000:]
    killed = Path(cfg.out)
    assert len(_rows(killed / "episodes.csv")) == 3 * 2
    assert len(torch.load(killed / deep_loop.STATE_FILES[3 % 2], weights_only=False)["pending"]) == 1
    run_tasks(train.run, [cfg], workers=2)
    whole = plant_runs["two"]
    for f in ("episodes.csv", "options.csv"):
        assert _rows(killed / f) == _rows(whole / f), f
    assert (killed / "learner_state.json").read_bytes() == (whole / "learner_state.json").read_bytes()
    assert (killed / "checkpoint.json").read_bytes() == (whole / "checkpoint.json").read_bytes()


@pytest.mark.parametrize("name, settings, message", [
    ("mappo", {"plants": 0}, r"DeepPpoConfig: plants: must be a whole number from 1 to "
                             r"episodes_per_batch \(4\), got 0"),
    ("ippo", {"plants": 5}, r"plants: must be a whole number from 1 to episodes_per_batch \(4\), "
                            r"got 5"),
    ("mappo", {"plants": 1.5}, r"plants: must be a whole number .* got 1.5"),
    ("mappo", {"plants": True}, r"plants: must be a whole number .* got True"),
    ("mappo", {"plants": 2, "episode_streams": False}, r"episode_streams: false with plants 2"),
    ("mappo", {"episode_streams": "yes"}, r"episode_streams: must be true or false"),
    ("qmix", {"plants": 2}, r"DeepQmixConfig: plants: must be 1 for QMIX, got 2: QMIX updates "
                            r"after every episode"),
])
def test_a_bad_plants_setting_is_named(name, settings, message) -> None:
    from amarl_sim.util.errors import ConfigError

    with pytest.raises(ConfigError, match=message):
        learner_config(name, settings)


def test_plants_with_the_monitor_or_a_scenario_is_refused_before_planning(tmp_path) -> None:
    from amarl_sim.util.errors import ConfigError

    for extra in ({"monitor": True}, {"scenario": "source-x2:valve_north@1"}):
        cfg = TrainConfig(world="C", learner="ippo", method="amarl-shield", episodes=4,
                          out=str(tmp_path / "x"), progress=False,
                          learner_config={"plants": 2}, **extra)
        with pytest.raises(ConfigError, match=r"train: learner_config.plants: 2 plants with "):
            train.run(cfg)
        assert not (tmp_path / "x" / "config.json").exists()


def test_a_daemonic_process_cannot_start_plants_and_says_so(monkeypatch) -> None:
    import multiprocessing

    from amarl_sim.learners.deep.plants import PlantPool
    from amarl_sim.util.errors import ConfigError

    me = multiprocessing.current_process()
    monkeypatch.setattr(me, "_config", {**me._config, "daemon": True})
    with pytest.raises(ConfigError, match=r"learner_config: plants: 2 plants need worker "
                       r"processes, which a daemonic process cannot start"):
        PlantPool(None, 2)


def test_a_run_whose_learner_defaults_changed_is_not_resumed_or_called_done(
        tmp_path: Path) -> None:
    """``config.json`` holds the settings given, not the defaults they fill in: a finished QMIX
    run whose ``learner_config.json`` was made with other defaults (here 4 steps an episode,
    as the first revision of QMIX's defaults wrote) is refused by name, not
    taken as done under today's."""
    from amarl_sim.util.errors import ConfigError

    out = tmp_path / "run"
    cfg = TrainConfig(world="C", learner="qmix", method="amarl", episodes=2, seed=0,
                      out=str(out), progress=False, learner_config={"batch_size": 16})
    train.run(cfg)
    path = out / "learner_config.json"
    older = json.loads(path.read_text())
    older["updates_per_episode"] = 4
    path.write_text(json.dumps(older, indent=2) + "\n")
    before = (out / "episodes.csv").read_bytes()
    with pytest.raises(ConfigError, match=r"learner_config.json.*updates_per_episode \(4 there, 16 now\)"):
        train.run(cfg)
    assert (out / "episodes.csv").read_bytes() == before  # nothing written over
