"""The command line as a user runs it: worlds, show, rollout (JSON and video), errors."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from amarl_sim.cli import build_parser, main


def amarl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "amarl_sim.cli", *args], capture_output=True,
                          text=True, check=False)


def test_worlds_json(capsys) -> None:
    assert main(["worlds", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["C", "A", "B", "E"]
    assert [r["patrol_points"] for r in rows] == [4, 6, 8, 24]


def test_no_pybullet_banner_on_stdout_or_stderr() -> None:
    r = amarl("worlds", "--json")
    assert r.returncode == 0, r.stderr
    assert [w["name"] for w in json.loads(r.stdout)] == ["C", "A", "B", "E"]  # JSON and nothing else
    # Importing the simulator loads pybullet, whose module init prints a build-time banner.
    r = subprocess.run([sys.executable, "-c", "import amarl_sim.sim.physics; print('ok')"],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0 and r.stdout == "ok\n", r.stdout + r.stderr
    assert "build time" not in r.stderr, r.stderr


def test_show_writes_the_picture(tmp_path: Path, plant_c) -> None:
    out = tmp_path / "map_c.png"
    assert main(["show", "C", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 600


ROUTES = ["--route", "robot_0=p1,p4,depot", "--route", "robot_1=p2,p3,depot"]


def test_rollout_json_is_byte_for_byte_reproducible(plant_c) -> None:
    runs = [amarl("rollout", "C", "--fleet", "runner,runner", *ROUTES, "--seed", "0", "--json")
            for _ in range(2)]
    docs = []
    for r in runs:
        assert r.returncode == 0, r.stderr
        doc = json.loads(r.stdout)  # stdout holds the JSON and nothing else
        doc.pop("wall_time_s")
        docs.append(json.dumps(doc, sort_keys=True))
    assert docs[0] == docs[1]
    doc = json.loads(docs[0])
    for key in ("world", "seed", "physics_steps", "robots"):
        assert key in doc
    r0 = doc["robots"]["robot_0"]
    for key in (
        "energy_used_pct",
        "battery_left_pct",
        "risk",
        "distance_m",
        "sim_time_s",
        "options",
    ):
        assert key in r0
    assert [o["target"] for o in r0["options"]] == ["p1", "p4", "depot"]


def test_rollout_video_frames_are_readable_and_change_nothing(tmp_path: Path, plant_c) -> None:
    video = tmp_path / "c.mp4"
    with_video = amarl("rollout", "C", *ROUTES, "--json", "--video", str(video))
    without = amarl("rollout", "C", *ROUTES, "--json")
    assert with_video.returncode == 0, with_video.stderr
    a, b = json.loads(with_video.stdout), json.loads(without.stdout)
    assert a.pop("video_renderer") in ("egl", "tiny")
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b  # recording does not change the physics
    meta = json.loads(video.with_name("c.mp4.json").read_text())
    assert meta["codec"] == "h264" and meta["view"] == "overview" and meta["hud"]
    assert meta["sim_time_s"] == [0.0, pytest.approx(a["sim_time_s"])]  # start to end
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") in (b"avc1", b"h264")
    frames = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames += 1
        assert frame.shape == (meta["height"], 640, 3) and meta["height"] > 480  # HUD below
    assert frames == meta["frames"]
    assert frames >= 0.8 * a["sim_time_s"] / 0.5  # one frame per 0.5 s of simulated time


def test_noise_off_gives_the_same_rollout_whatever_the_seed(plant_c) -> None:
    docs = {}
    for noise, seed in (("on", "0"), ("on", "7"), ("off", "0"), ("off", "7")):
        r = amarl("rollout", "C", *ROUTES, "--seed", seed, "--noise", noise, "--json")
        assert r.returncode == 0, r.stderr
        doc = json.loads(r.stdout)
        for key in ("wall_time_s", "seed"):
            doc.pop(key)
        docs[(noise, seed)] = doc
    assert docs[("off", "0")] == docs[("off", "7")] and docs[("off", "0")]["noise"] == "off"
    assert docs[("on", "0")] != docs[("on", "7")]  # the noisy plant: each seed its own mission


@pytest.mark.parametrize(
    "args,words",
    [
        (["rollout", "C", "--route", "robot_0=p1,p9"], "unknown target 'p9'"),
        (["rollout", "C", "--route", "robot_7=p1"], "unknown robot 'robot_7'"),
        (["rollout", "C", "--fleet", "runner,tank"], "unknown robot type 'tank'"),
        (["rollout", "Q"], "neither a bundled world nor a world file"),
    ],
)
def test_bad_arguments_are_named(args: list[str], words: str, plant_c) -> None:
    r = amarl(*args)
    assert r.returncode == 2 and words in r.stderr, r.stderr


def test_synth_prints_the_allocation_and_the_mask_envelope(tmp_path: Path, capsys, plant_c) -> None:
    assert main(["synth", "C", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "robot_0" in out and "robot_1" in out and "bound 0.1" in out
    assert "AMARL mask: the worst route it allows" in out and "within the bound 0.1" in out
    alloc = json.loads((tmp_path / "allocation.json").read_text())
    assert alloc["mask_within_bound"] and alloc["mask_team_risk"] <= 0.1
    # The worst route the mask allows is at least the verified one (equal where the verified
    # route is the worst; the two sums are made in other orders, so to rounding).
    assert all(r["mask_risk"] >= r["completed_risk"] * (1 - 1e-12) for r in alloc["robots"])


def test_version_and_defaults_in_help(capsys) -> None:
    from amarl_sim import __version__

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"amarl {__version__}"
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for shown in ("--episodes EPISODES (default: 200)", "--seed SEED (default: 0)",
                  "(default: wolf_phc)", "(default: runner,runner)"):
        assert shown in text
    with pytest.raises(SystemExit):
        main(["rollout", "--help"])
    assert "(default: overview)" in " ".join(capsys.readouterr().out.split())


def test_every_help_page_prints() -> None:
    """`amarl --help` and each subcommand's --help exit 0 (a help string argparse cannot
    expand fails only when the page is printed)."""
    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    for argv in (["--help"], *([name, "--help"] for name in commands)):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 0, argv


def test_exit_codes_say_what_went_wrong(monkeypatch, capsys) -> None:
    from amarl_sim.experiments import train
    from amarl_sim.synthesis.allocation import Infeasibility, InfeasibleError

    def no_safe_policy(cfg, files=None):
        raise InfeasibleError(Infeasibility(("team risk above the bound",), best_risk=0.31))

    monkeypatch.setattr(train, "run", no_safe_policy)
    assert main(["train", "C"]) == 3
    assert "no safe policy: team risk above the bound" in capsys.readouterr().err

    def crash(cfg, files=None):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(train, "run", crash)
    assert main(["train", "C"]) == 4  # not 1, which means a failed mission
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError: a bug" in err
    with pytest.raises(SystemExit) as exited:  # argparse's own exit: the shell sees 2
        main(["train", "C", "--learner", "sarsa"])
    assert exited.value.code == 2
    assert "unknown learner 'sarsa'; use one of: iql, team_q, wolf_phc" in capsys.readouterr().err


def test_rollout_is_a_library_function(plant_c) -> None:
    from amarl_sim.experiments.rollout import rollout
    from amarl_sim.util.errors import ConfigError

    as_dict = rollout("C", "runner,runner", {"robot_0": ["p1", "depot"]}, seed=3)
    as_cli = rollout("C", "runner,runner", ["robot_0=p1,depot"], seed=3)
    as_dict.pop("wall_time_s"), as_cli.pop("wall_time_s")
    assert as_dict == as_cli and as_dict["seed"] == 3
    assert [o["target"] for o in as_dict["robots"]["robot_0"]["options"]] == ["p1", "depot"]
    with pytest.raises(ConfigError, match="unknown target 'p9'"):
        rollout("C", "runner,runner", {"robot_0": ["p9"]})
    with pytest.raises(ConfigError, match="unknown view 'side'"):
        rollout("C", "runner,runner", {"robot_0": ["p1"]}, video="x.mp4", view="side")


def test_a_bundled_map_without_its_papers_fleet_is_told_which_that_is() -> None:
    from amarl_sim.cli import fleet_hint

    # `--fleet` defaults to two Runners: Map B's experiment adds a Scutum.
    assert fleet_hint("B", "runner,runner") == (
        "map B's experiment in the paper has the fleet runner,runner,scutum: "
        "--fleet runner,runner,scutum"
    )
    assert fleet_hint("B", "runner,runner,scutum") is None
    assert fleet_hint("C", "runner,runner") is None
    assert fleet_hint("worlds/map_b.yaml", "runner,runner") is None  # a file: no paper fleet
    # Map E, beyond the paper: the six robots it is laid out for.
    six = "runner,runner,runner,runner,scutum,scutum"
    assert fleet_hint("E", "runner,runner") == f"map E is laid out for the fleet {six}: --fleet {six}"
    assert fleet_hint("E", six) is None


def test_demo_runs_end_to_end_and_says_where_everything_is(tmp_path: Path, plant_c) -> None:
    # README's main job, as a user runs it (here with a one-seed, two-episode experiment).
    out = tmp_path / "demo"
    r = subprocess.run(
        [sys.executable, "-m", "amarl_sim.cli", "demo", "--out", str(out), "--seeds", "1",
         "--episodes", "2", "--workers", "1"],
        capture_output=True, text=True,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    for name in ("map_c.png", "rollout_c.mp4", "rollout_c.json", "map_c/risk.png",
                 "map_c/battery.png"):
        assert (out / name).stat().st_size > 0, name
        assert str(out / name) in r.stdout, name  # it says where each one is
    summary = (out / "map_c" / "summary.md").read_text()
    assert "Independent-Q" in summary and "success rate (last 2)" in summary  # 2-episode runs
    sidecar = json.loads((out / "rollout_c.mp4.json").read_text())
    assert sidecar["codec"] == "h264" and sidecar["frames"] > 10
    assert sidecar["shadow_map"] is False  # EGL without its shadow map, or TinyRenderer
    assert len(list((out / "map_c" / "runs").iterdir())) == 6  # 3 learners x RL, AMARL x 1 seed
    # Again with other settings: refused before the picture and the rollout are made again.
    made = {name: (out / name).stat().st_mtime_ns for name in ("map_c.png", "rollout_c.mp4",
                                                                "rollout_c.json")}
    again = subprocess.run(
        [sys.executable, "-m", "amarl_sim.cli", "demo", "--out", str(out), "--seeds", "1",
         "--episodes", "1", "--workers", "1"],
        capture_output=True, text=True,
    )
    assert again.returncode == 2 and "episodes (2 there, 1 now)" in again.stderr, again.stderr
    assert {name: (out / name).stat().st_mtime_ns for name in made} == made


def test_worker_and_episode_counts_below_their_range_are_refused(tmp_path, capsys) -> None:
    assert main(["synth", "C", "--workers", "0", "--out", str(tmp_path / "s")]) == 2
    assert "--workers: 0: must be >= 1" in capsys.readouterr().err
    assert main(["demo", "--episodes", "-1", "--out", str(tmp_path / "d")]) == 2
    assert "--episodes: -1: must be >= 0" in capsys.readouterr().err
    assert not (tmp_path / "s").exists() and not (tmp_path / "d").exists()


def test_an_allocation_for_rl_is_refused_not_ignored(tmp_path, capsys) -> None:
    alloc = tmp_path / "allocation.json"
    alloc.write_text("{}")
    assert main(["train", "C", "--method", "rl", "--allocation", str(alloc),
                 "--out", str(tmp_path / "run")]) == 2
    assert "RL learns without an allocation" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_settings_files_world_and_fleet_errors_name_the_file(tmp_path, capsys) -> None:
    for text, words in (("world: Z\n", "world: 'Z': neither a bundled world"),
                        ("world: C\nfleet: [runner, tank]\n", "fleet: unknown robot type 'tank'")):
        cfg = tmp_path / "grid.yaml"
        cfg.write_text(text)
        assert main(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "g")]) == 2
        assert f"amarl: error: {cfg}: {words}" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["train", "reproduce"])
def test_an_empty_scenario_is_refused_not_taken_for_none(command, capsys) -> None:
    # `--scenario "$SCENARIO"` with the variable unset ran with no plant change at all.
    with pytest.raises(SystemExit) as exit_:
        main([command, "C", "--scenario", " "])
    assert exit_.value.code == 2
    assert "argument --scenario: empty" in capsys.readouterr().err


def test_learner_settings_from_the_command_line(tmp_path: Path, capsys) -> None:
    """``amarl train --learner-set FIELD=VALUE``: YAML scalars, each field once, checked by the
    learner's config before anything is planned or written."""
    from amarl_sim.cli import learner_settings
    from amarl_sim.util.errors import ConfigError

    assert learner_settings(["plants=2", "lr=0.001", "episode_streams=true", "x="]) == {
        "plants": 2, "lr": 0.001, "episode_streams": True, "x": ""}
    for bad in (["plants"], ["=2"], ["plants=2", "plants=3"]):
        with pytest.raises(ConfigError, match="--learner-set"):
            learner_settings(bad)
    out = tmp_path / "run"
    for learner, pair, said in (("qmix", "plants=2", "must be 1 for QMIX"),
                                ("mappo", "plantz=2", "plantz: unknown field")):
        code = main(["train", "C", "--learner", learner, "--episodes", "1", "--out", str(out),
                     "--learner-set", pair])
        assert code == 2 and said in capsys.readouterr().err
        assert not out.exists()
