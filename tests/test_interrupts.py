"""Ctrl-C and SIGTERM, sent for real to ``amarl`` in a subprocess: one line, exit 130 or 143,
records flushed, and the same command resumes. A closed pipe ends a command quietly."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from amarl_sim.util.interrupts import INTERRUPTED

LAST_LINE = f"amarl: {INTERRUPTED}"


def _as_from_a_shell() -> None:
    """The child's signals as a shell gives them: none blocked, SIGINT and SIGTERM at their
    defaults. A child inherits its parent's blocked and ignored signals, and a library loaded
    by an earlier test in this process (a thread pool, Ray's driver) may leave some blocked."""
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)


def _start(args: list[str], err: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "amarl_sim.cli", *args],
                            stdout=subprocess.DEVNULL, stderr=err.open("w"),
                            preexec_fn=_as_from_a_shell)


def _wait_for(ready, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while not ready():
        assert proc.poll() is None, "the command ended before it could be interrupted"
        assert time.monotonic() - t0 < timeout_s, "the command never got going"
        time.sleep(0.05)


def _interrupt(proc: subprocess.Popen, sig: int, err: Path) -> str:
    proc.send_signal(sig)
    proc.wait(timeout=60)
    text = err.read_text()
    assert "Traceback" not in text, text
    assert text.replace("\r", "\n").strip().splitlines()[-1] == LAST_LINE, text[-500:]
    return text


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]


def _episodes_done(out: Path) -> int:
    return json.loads((out / "checkpoint.json").read_text())["episodes_done"]


TRAIN = ["train", "C", "--method", "rl", "--learner", "iql", "--episodes", "6", "--seed", "5"]


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_training_resumes_to_the_same_records(tmp_path: Path, plant_c, sig, code):
    out, err = tmp_path / "run", tmp_path / "err.txt"
    proc = _start([*TRAIN, "--out", str(out)], err)
    _wait_for(lambda: (out / "checkpoint.json").exists(), proc)
    _interrupt(proc, sig, err)
    assert proc.returncode == code
    done = _episodes_done(out)
    assert 1 <= done < 6
    # Records flushed up to the checkpoint (a partial episode is cut when the run resumes).
    assert len(_rows(out / "episodes.csv")) >= 2 * done
    again = subprocess.run([sys.executable, "-m", "amarl_sim.cli", *TRAIN, "--out", str(out)],
                           capture_output=True, text=True, check=False)
    assert again.returncode == 0, again.stderr
    if sig == signal.SIGINT:  # the records of a run that was never interrupted
        whole = tmp_path / "whole"
        subprocess.run([sys.executable, "-m", "amarl_sim.cli", *TRAIN, "--out", str(whole)],
                       capture_output=True, check=True)
        assert _rows(out / "episodes.csv") == _rows(whole / "episodes.csv")
    else:
        assert [int(r["episode"]) for r in _rows(out / "episodes.csv")] == [
            e for e in range(6) for _ in range(2)
        ]


def test_interrupted_reproduce_stops_its_workers(tmp_path: Path, plant_c) -> None:
    out, err = tmp_path / "grid", tmp_path / "err.txt"
    args = ["reproduce", "C", "--methods", "rl", "--learners", "iql", "--seeds", "2",
            "--episodes", "200", "--workers", "2", "--out", str(out)]
    proc = _start(args, err)
    _wait_for(lambda: any(out.glob("runs/*/checkpoint.json")), proc)
    _interrupt(proc, signal.SIGINT, err)
    assert proc.returncode == 130
    # No worker goes on writing once the command has ended.
    ckpts = sorted(out.glob("runs/*/checkpoint.json"))
    before = [(p, p.stat().st_mtime_ns) for p in ckpts]
    time.sleep(1.5)
    assert [(p, p.stat().st_mtime_ns) for p in ckpts] == before
    assert all(0 < _episodes_done(p.parent) < 200 for p in ckpts)


def test_interrupted_synth_during_calibration(tmp_path: Path, plant_c) -> None:
    err = tmp_path / "err.txt"
    # The solo calibration, eight rollouts per option: one no other test has cached, and long
    # enough (about 10 s on a quiet machine; 2 rollouts ended before the signal) to be caught.
    proc = _start(["synth", "C", "--calibration", "solo", "--calibration-rollouts", "8",
                   "--out", str(tmp_path / "s")], err)
    _wait_for(lambda: "calibrating" in err.read_text(), proc)
    _interrupt(proc, signal.SIGINT, err)
    assert proc.returncode == 130


def test_terminated_rollout(tmp_path: Path, plant_c) -> None:
    err, video = tmp_path / "err.txt", tmp_path / "r.mp4"
    stops = ",".join(["p1", "p4"] * 8 + ["depot"])
    proc = _start(["rollout", "C", "--route", f"robot_0={stops}", "--video", str(video)], err)
    _wait_for(video.exists, proc)  # the recorder opens its file when the physics starts
    _interrupt(proc, signal.SIGTERM, err)
    assert proc.returncode == 143


def test_ctrl_c_through_code_run_from_a_string_exits_130(tmp_path: Path) -> None:
    # CPython marks a KeyboardInterrupt "unhandled" when it leaves code run from a string (as
    # a dataclass or namedtuple being made is), and `python -m` then ends by SIGINT (-2) after
    # the command returned 130: a signal landing there made the calibration's test flaky.
    (tmp_path / "ctrl_c_probe.py").write_text(
        "import sys\n"
        "from amarl_sim import cli\n"
        "def _interrupted(args):\n"
        "    exec('raise KeyboardInterrupt')\n"
        "cli.cmd_worlds = _interrupted\n"
        "sys.exit(cli.main(['worlds']))\n"
    )
    proc = subprocess.run([sys.executable, "-m", "ctrl_c_probe"], cwd=tmp_path,
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == LAST_LINE


def test_numpy_random_loads_before_the_work_starts() -> None:
    # Loaded lazily at the first draw, numpy.random's compiled modules swallowed a Ctrl-C that
    # landed during their import (about 1 in 10 signals sent 20-40 ms into a calibration).
    code = "import sys, amarl_sim.sim.mission; print('numpy.random' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)
    assert proc.stdout.strip() == "True"


def test_a_closed_pipe_ends_quietly() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "amarl_sim.cli", "worlds", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line: `| head -0`
    _, stderr = proc.communicate(timeout=60)
    assert stderr.decode() == ""
    assert proc.returncode == 128 + signal.SIGPIPE


def _start_in(cache: Path, args: list[str], err: Path) -> subprocess.Popen:
    """:func:`_start` with a cache of its own (a cold start)."""
    return subprocess.Popen([sys.executable, "-m", "amarl_sim.cli", *args],
                            stdout=subprocess.DEVNULL, stderr=err.open("w"),
                            preexec_fn=_as_from_a_shell,
                            env={**os.environ, "AMARL_CACHE_DIR": str(cache)})


def _lines(files: list[Path]) -> list[str]:
    return files[0].read_text().splitlines() if files else []


def test_terminated_planning_stops_at_once_and_the_rerun_keeps_its_paths(tmp_path: Path) -> None:
    cache, err = tmp_path / "cache", tmp_path / "err.txt"
    show = ["show", "B", "--fleet", "runner", "--out", str(tmp_path / "b.png")]
    proc = _start_in(cache, show, err)  # Map B: 36 pairs, seconds each
    _wait_for(lambda: len(_lines(list(cache.glob("paths/B_*.partial.jsonl")))) >= 3, proc)
    t0 = time.monotonic()
    _interrupt(proc, signal.SIGTERM, err)
    assert proc.returncode == 143 and time.monotonic() - t0 < 5.0
    (partial,) = cache.glob("paths/B_*.partial.jsonl")
    kept = partial.read_text()
    time.sleep(1.0)
    assert partial.read_text() == kept  # no planning process outlived the command
    assert not list(cache.glob("paths/B_*[0-9a-f].json"))
    # The rerun goes on from the kept paths: a kept path is used as it is (marked here by
    # repeating its first vertex), the pairs after it are planned.
    first = json.loads(kept.splitlines()[0])
    first["path"].insert(0, first["path"][0])
    partial.write_text("\n".join([json.dumps(first), *kept.splitlines()[1:]]) + "\n")
    again = subprocess.run([sys.executable, "-m", "amarl_sim.cli", *show], capture_output=True,
                           text=True, env={**os.environ, "AMARL_CACHE_DIR": str(cache)},
                           check=False)
    assert again.returncode == 0, again.stderr[-2000:]
    (entry,) = cache.glob("paths/B_*[0-9a-f].json")
    paths = json.loads(entry.read_text())
    assert paths[first["pair"]] == first["path"] and len(paths) == 36
    assert not partial.exists()


def test_terminated_team_calibration_stops_its_workers_at_once(tmp_path: Path, plant_c) -> None:
    cache, err = tmp_path / "cache", tmp_path / "err.txt"
    # Map C's paths from the session's cache; a team calibration no other test has made
    # (the noiseless plant, at another confidence), on two worker processes.
    for f in (Path(os.environ["AMARL_CACHE_DIR"]) / "paths").glob("C_*.json"):
        (cache / "paths").mkdir(parents=True, exist_ok=True)
        (cache / "paths" / f.name).write_bytes(f.read_bytes())
    proc = _start_in(cache, ["synth", "C", "--noise", "off", "--confidence", "0.9",
                             "--workers", "2", "--out", str(tmp_path / "s")], err)
    # In its first round: eight jobs queued for the two workers, a minute of missions that
    # the command does not wait for (what was done is kept: test_team_calibration.py).
    _wait_for(lambda: "team calibration C" in err.read_text(), proc, timeout_s=300)
    time.sleep(2.0)
    t0 = time.monotonic()
    _interrupt(proc, signal.SIGTERM, err)
    assert proc.returncode == 143 and time.monotonic() - t0 < 5.0
