"""Policy files and ``amarl play``: the policy a short training run writes, played back in the
physics with its video; the named errors for another world, fleet or format version; export
from a run folder, also from one made before the observation carried the robot type."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from amarl_sim.cli import main
from amarl_sim.env import PatrolEnv, RenderConfig
from amarl_sim.experiments import play, policy, train
from amarl_sim.experiments.train import TrainConfig
from amarl_sim.util.errors import ConfigError

ALLOC = {"robot_0": ["p1", "p4"], "robot_1": ["p2", "p3"]}


@pytest.fixture(scope="module")
def trained(tmp_path_factory, plant_c) -> Path:
    """A 3-episode Team-Q AMARL run on Map C (Team-Q: the learner whose greedy choice depends
    on the other robots' running options)."""
    tmp = tmp_path_factory.mktemp("trained")
    alloc = {
        "robots": [{"robot_id": r, "points": pts} for r, pts in ALLOC.items()],
        "provenance": {"world_hash": plant_c.world.hash, "fleet_hash": plant_c.fleet.hash},
    }
    (tmp / "allocation.json").write_text(json.dumps(alloc))
    cfg = TrainConfig(world="C", learner="team_q", method="amarl", episodes=3, seed=0,
                      out=str(tmp / "run"), progress=False,
                      allocation_file=str(tmp / "allocation.json"))
    return Path(train.run(cfg).out)


def test_train_writes_a_policy_that_plays_in_the_physics(trained, plant_c, tmp_path,
                                                         capsys) -> None:
    data = json.loads((trained / "policy.json").read_text())
    assert (data["format"], data["format_version"]) == (policy.FORMAT, policy.FORMAT_VERSION)
    assert data["world"]["hash"] == plant_c.world.hash
    assert data["fleet"]["hash"] == plant_c.fleet.hash
    assert (data["method"], data["learner"]["name"], data["training"]["episodes"]) == (
        "amarl", "team_q", 3)
    assert data["observation"]["names"][-1] == "robot_type"
    assert {r["robot_id"]: r["points"] for r in data["allocation"]["robots"]} == ALLOC

    video = tmp_path / "play_c.mp4"
    cfg = play.PlayConfig(policy=str(trained / "policy.json"), episodes=2, seed=0,
                          video=str(video), progress=False,
                          render=RenderConfig(width_px=160, height_px=120,
                                              frame_every_s=20.0))
    report = play.run(cfg)
    assert report["summary"]["episodes"] == 2 and [e["seed"] for e in report["episodes"]] == [0, 1]
    for ep in report["episodes"]:
        assert ep["outcome"] in ("success", "failure", "stopped")
        assert ep["risk_within_bound"] == (ep["team_risk"] <= 0.1)
        assert ep["battery_ok"] == all(r["battery_left_pct"] >= 30.0 for r in ep["robots"].values())
        for rid, r in ep["robots"].items():  # played under the allocation's mask
            assert set(r["route"]) <= {*ALLOC[rid], "depot"}, r["route"]
    successes = sum(ep["outcome"] == "success" for ep in report["episodes"])
    assert report["summary"]["successes"] == successes
    meta = json.loads((tmp_path / "play_c.mp4.json").read_text())
    assert meta["frames"] >= 4 and video.stat().st_size > 1000
    assert report["video_renderer"] == meta["renderer"]

    # Greedy and deterministic: the same episodes again through the CLI, without a video.
    code = main(["play", str(trained / "policy.json"), "--episodes", "2", "--json"])
    again = json.loads(capsys.readouterr().out)
    assert code == (0 if successes == 2 else 1)
    assert again["episodes"] == report["episodes"]


def test_playing_learns_nothing(trained, plant_c) -> None:
    loaded = policy.read(trained / "policy.json")
    learner = loaded.learner()
    before = json.dumps(learner.state_dict()["q"], sort_keys=True)
    env = PatrolEnv(plant_c, allocation=loaded.quotas())
    rep = play.play_episode(env, learner, policy.observation_key(loaded, env.observation_names), 0)
    env.close()
    assert rep["outcome"] in ("success", "failure", "stopped")
    assert json.dumps(learner.state_dict()["q"], sort_keys=True) == before


def _edited(src: Path, dst: Path, edit) -> str:
    data = json.loads(src.read_text())
    edit(data)
    dst.write_text(json.dumps(data))
    return str(dst)


def test_another_world_fleet_or_format_is_a_named_error(trained, tmp_path, capsys) -> None:
    path = trained / "policy.json"
    cases = [
        ({"world": "A"}, "world.hash"),  # another bundled world
        ({"fleet": "runner,scutum"}, "fleet.hash"),  # another fleet on the same world
        ({"policy": _edited(path, tmp_path / "w.json",
                            lambda d: d["world"].update(hash="0123456789abcdef"))},
         "world.hash"),  # the world file changed since training
        ({"policy": _edited(path, tmp_path / "old.json", lambda d: d.update(format_version=0))},
         "format_version"),
        ({"policy": _edited(path, tmp_path / "new.json", lambda d: d.update(format_version=99))},
         "format_version"),
        ({"policy": _edited(path, tmp_path / "f.json", lambda d: d.update(format="other"))},
         "format"),
        ({"policy": _edited(path, tmp_path / "l.json", lambda d: d["learner"].pop("state"))},
         "learner.state"),
    ]
    for change, field in cases:
        cfg = play.PlayConfig(**{"policy": str(path), "progress": False, **change})
        with pytest.raises(ConfigError) as info:
            play.run(cfg)
        assert info.value.field == field, (change, info.value)
    with pytest.raises(ConfigError, match="an older format version 0"):
        play.run(play.PlayConfig(policy=str(tmp_path / "old.json"), progress=False))
    # The command line names it and exits 2, before any planning.
    assert main(["play", str(path), "--world", "A"]) == 2
    err = capsys.readouterr().err
    assert "world.hash" in err and "trained for world C" in err


def test_export_from_a_run_folder_also_of_the_older_observation(trained, tmp_path) -> None:
    out = policy.export(trained, tmp_path / "x.json")
    assert json.loads(out.read_text()) == json.loads((trained / "policy.json").read_text())
    # A run from before the type joined the observation: its checkpoint has no version, its
    # tables' keys lack the last entry. The policy says so, and play builds such keys.
    old = tmp_path / "old_run"
    shutil.copytree(trained, old)
    ckpt = json.loads((old / "checkpoint.json").read_text())
    del ckpt["observation_version"]
    ckpt["episodes_done"] = 2  # and, as if it had been interrupted, an episode to go
    (old / "checkpoint.json").write_text(json.dumps(ckpt))
    run_cfg = json.loads((old / "config.json").read_text())
    (old / "config.json").write_text(json.dumps({**run_cfg, "out": str(old)}))
    exported = policy.read(policy.export(old, tmp_path / "old.json"))
    assert exported.data["observation"]["version"] == 1
    assert exported.observation == policy.read(out).observation[:-1]
    key = policy.observation_key(exported, policy.read(out).observation)
    assert key([3, 2, 1, 0, 4, 3, 0]) == (3, 2, 1, 0, 4, 3)
    # ... and training refuses to go on learning from it (its states would not match).
    with pytest.raises(ConfigError, match="observation layout 1"):
        train.run(TrainConfig(world="C", learner="team_q", method="amarl", episodes=3, seed=0,
                              out=str(old), progress=False,
                              allocation_file=str(trained.parent / "allocation.json")))
    # An unfinished run has no final policy yet.
    (old / "learner_state.json").unlink()
    with pytest.raises(ConfigError, match="has not finished"):
        policy.export(old, tmp_path / "y.json")


def test_export_and_play_a_run_of_the_code_before_policy_files(tmp_path, capsys) -> None:
    """A run folder as ``amarl train`` wrote it before policy files (tests/golden/
    run_c_amarl_iql_v1): exported through the command line, then played for an episode."""
    run = tmp_path / "run"
    shutil.copytree(Path(__file__).parent / "golden" / "run_c_amarl_iql_v1", run)
    out = tmp_path / "policies" / "map_c_amarl_iql.json"
    assert main(["export", str(run), "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    data = policy.read(out).data
    assert (data["method"], data["learner"]["name"], data["training"]["episodes"]) == (
        "amarl", "iql", 2)
    assert data["observation"]["version"] == 1 and "robot_type" not in data["observation"]["names"]
    assert data["learner"]["state"] == json.loads((run / "learner_state.json").read_text())
    assert main(["export", str(run)]) == 0  # by default into the run folder
    assert str(run / "policy.json") in capsys.readouterr().out
    assert json.loads((run / "policy.json").read_text()) == data
    code = main(["play", str(out), "--episodes", "1", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert report["learner"] == "iql" and report["trained_episodes"] == 2
    assert code == (0 if report["episodes"][0]["outcome"] == "success" else 1)
    for rid, r in report["episodes"][0]["robots"].items():
        assert set(r["route"]) <= {*ALLOC[rid], "depot"}, r["route"]
    # Not a finished run folder: named, exit 2.
    assert main(["export", str(tmp_path)]) == 2
    assert "config.json" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["map_c_amarl_iql.json", "map_c_rl_iql.json"])
def test_the_shipped_map_c_policies_play_as_their_readme_says(name, capsys) -> None:
    """policies/ ships the grid's policies: they load in this program (world and fleet hashes,
    format version) and play; Map C's AMARL policy succeeds within the bound, its RL one
    breaks the bound (policies/README.md)."""
    path = Path(__file__).resolve().parents[1] / "policies" / name
    assert main(["play", str(path), "--episodes", "2", "--seed", "0", "--json"]) in (0, 1)
    report = json.loads(capsys.readouterr().out)
    risks = [e["team_risk"] for e in report["episodes"]]
    assert [e["outcome"] for e in report["episodes"]] == ["success", "success"]
    if "_amarl_" in name:
        assert max(risks) <= 0.1
    else:
        assert min(risks) > 0.1


def test_a_run_on_relative_world_and_fleet_files_exports_and_plays_from_elsewhere(
    tmp_path, monkeypatch, plant_c
) -> None:
    """Training named `my_plant.yaml` and `fleet/my_fleet.yaml` relative to where it ran; the
    export and play find them from any folder."""
    from amarl_sim import assets
    from amarl_sim.experiments import policy
    from amarl_sim.experiments.play import PlayConfig
    from amarl_sim.experiments.play import run as play
    from amarl_sim.experiments.train import TrainConfig
    from amarl_sim.experiments.train import run as train

    work = tmp_path / "work"
    (work / "fleet").mkdir(parents=True)
    (work / "my_plant.yaml").write_text(assets.world_path("C").read_text())
    (work / "fleet" / "my_fleet.yaml").write_text(assets.fleet_file_path().read_text())
    monkeypatch.chdir(work)
    train(TrainConfig(world="my_plant.yaml", fleet_file="fleet/my_fleet.yaml", learner="iql",
                      method="rl", episodes=1, out="runs/t_custom", progress=False))
    monkeypatch.chdir(tmp_path)
    out = policy.export(work / "runs" / "t_custom", tmp_path / "pol.json")
    pol = policy.read(out)
    assert pol.world == "my_plant.yaml" and pol.data["world"]["file"] == str(work / "my_plant.yaml")
    report = play(PlayConfig(policy=str(out), episodes=1, progress=False))
    assert len(report["episodes"]) == 1
