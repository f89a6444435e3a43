"""What a training run writes episode by episode, and the rules it keeps between episodes,
shared by the two training loops: the tables' (``train.py``, option by option) and the
networks' (``train_deep.py``, whole episodes).

``episodes.csv`` has one row per episode and robot, ``options.csv`` one per executed option;
both are flushed to disk after each episode, before the checkpoint, so that a run killed at
any point and resumed keeps the rows of its finished episodes and drops a partial one's.
"""

from __future__ import annotations

import csv
import os
import sys
from pathlib import Path
from types import TracebackType
from typing import Any

from amarl_sim.env import DECISION_FIELDS, OBSERVATION_VERSION
from amarl_sim.experiments.metrics import battery_category
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import Mission

#: One row per episode and robot (``episodes.csv``).
CSV_FIELDS = [
    "episode", "robot", "robot_type", "success", "mission_success", "outcome", "failure", "risk",
    "team_risk", "battery_left_pct", "energy_used_pct", "distance_m", "options", "sim_time_s",
    "wall_time_s", "risk_violation", "battery_violation", "battery_required_pct",
    "battery_category", *DECISION_FIELDS,
]

#: One row per executed option (``options.csv``): what each option cost, for the comparison
#: with the abstraction table (benchmarks/assurance.py) and the runtime monitor.
OPTION_FIELDS = [
    "episode", "robot", "robot_type", "origin", "target", "success", "reason", "energy_pct",
    "risk", "duration_s", "travel_energy_pct", "travel_risk", "travel_s", "start_time_s",
]


def truncate_csv(path: Path, episodes_done: int, fields: list[str] = CSV_FIELDS) -> None:
    """Keep the rows of finished episodes only (a kill may have left a partial episode)."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        try:
            rows = [r for r in csv.DictReader(f) if int(r["episode"]) < episodes_done]
        except (KeyError, TypeError, ValueError, csv.Error):
            raise ConfigError(str(path), "episode", "not the records this program writes",
                              "delete the run folder to start afresh") from None
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(rows)


class EpisodeRecords:
    """A run's ``episodes.csv`` and ``options.csv``, open to append from episode ``start``.

    Made, it drops the rows of episodes from ``start`` on (what a kill left of a partial
    one); entered (``with``), it opens both files and writes their headers where they are new.

    Args:
        out: the run folder.
        start: the episodes done (the checkpoint's).
        mission: the world's mission (its risk bound and battery minimum, for the violation
            and battery columns).
    """

    def __init__(self, out: Path, start: int, mission: Mission) -> None:
        self.episodes_path = out / "episodes.csv"
        self.options_path = out / "options.csv"
        self.mission = mission
        truncate_csv(self.episodes_path, start)
        truncate_csv(self.options_path, start, OPTION_FIELDS)
        self._files: list[Any] = []

    def __enter__(self) -> EpisodeRecords:
        new_episodes = not self.episodes_path.exists()
        new_options = not self.options_path.exists()
        f = self.episodes_path.open("a", newline="")
        fo = self.options_path.open("a", newline="")
        self._files = [f, fo]
        self._rows = csv.DictWriter(f, CSV_FIELDS)
        if new_episodes:
            self._rows.writeheader()
        self._options = csv.DictWriter(fo, OPTION_FIELDS, extrasaction="ignore")
        if new_options:
            self._options.writeheader()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for handle in self._files:
            handle.close()
        self._files = []

    def write(self, ep: int, report: dict[str, Any], wall: float, required: float) -> None:
        """Episode ``ep``'s rows (its ``episode_report``, ``wall`` seconds of wall time, the
        battery minimum ``required`` % it ran under), then both files flushed to disk."""
        mission = self.mission
        ok = report["outcome"] == "success"
        for rid, r in report["robots"].items():
            self._rows.writerow({
                "episode": ep, "robot": rid, "robot_type": r["type"],
                "success": int(ok and r["success"]), "mission_success": int(ok),
                "outcome": report["outcome"], "failure": report["failure"],
                "risk": round(r["risk"], 8), "team_risk": round(report["team_risk"], 8),
                "battery_left_pct": round(r["battery_left_pct"], 6),
                "energy_used_pct": round(r["energy_used_pct"], 6),
                "distance_m": round(r["distance_m"], 4), "options": len(r["options"]),
                "sim_time_s": round(report["sim_time_s"], 4), "wall_time_s": round(wall, 4),
                "risk_violation": int(report["team_risk"] > mission.max_risk),
                "battery_violation": int(r["battery_left_pct"] < mission.min_battery_pct),
                "battery_required_pct": round(required, 4),
                "battery_category": battery_category(
                    r["battery_left_pct"], mission.min_battery_pct, ok
                ).value,
                **report.get("decisions", {}).get(rid, {}),
            })
            for o in r["options"]:
                self._options.writerow({"episode": ep, "robot": rid, "robot_type": r["type"],
                                        **o, "success": int(o["success"])})
        for handle in self._files:
            handle.flush()
            os.fsync(handle.fileno())


def say_resuming(run_name: str, out: Path, start: int, episodes: int) -> None:
    """On stderr, beside the progress bar: a run goes on at episode ``start`` of ``episodes``
    and keeps the records of the first ``start``."""
    print(f"{run_name}: resuming at episode {start} of {episodes} ({out}/ holds "
          f"the first {start})", file=sys.stderr, flush=True)


def check_observation_version(out: Path, state: dict, will_learn: bool) -> None:
    """A learner's states are observations: one of another layout (a checkpoint from before
    the robot type joined the observation is version 1) cannot go on learning here."""
    version = state.get("observation_version", 1)
    if will_learn and version != OBSERVATION_VERSION:
        raise ConfigError(
            str(out / "checkpoint.json"), "observation_version",
            f"the learner was trained on observation layout {version}, this program's is "
            f"{OBSERVATION_VERSION}: its table would not match the states",
            "delete the folder to start afresh (amarl export still reads the run)",
        )


#: Test-only: a run's process exits hard (``os._exit``) after this many episodes, once: the
#: first run to get there creates the marker file (``AMARL_TEST_EXIT_MARKER``) and dies; no
#: run dies again while it exists. Tests kill a worker mid-run with it (tests/test_backends.py).
TEST_EXIT_AFTER_EPISODE = "AMARL_TEST_EXIT_AFTER_EPISODE"
TEST_EXIT_MARKER = "AMARL_TEST_EXIT_MARKER"
#: The exit status of that exit (EX_TEMPFAIL).
TEST_EXIT_STATUS = 75


def exit_if_asked(episodes_done: int) -> None:
    """The test-only hard exit (:data:`TEST_EXIT_AFTER_EPISODE`), after a checkpoint."""
    at = os.environ.get(TEST_EXIT_AFTER_EPISODE)
    marker = os.environ.get(TEST_EXIT_MARKER)
    if not at or not marker or episodes_done != int(at):
        return
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return
    os._exit(TEST_EXIT_STATUS)


def episode_may_start(runtime: Any, episode: int) -> bool:
    """Whether a training loop runs ``episode``, given the run's runtime assurance
    (``amarl_sim.runtime.assurance``, or None): not once the run has stopped for want of a
    safe allocation (a resumed run that had stopped, too); else the runtime's scenario and
    monitor act before it, and a door shut and re-planned with nothing safe stops it there."""
    if runtime is None:
        return True
    if runtime.stopped:
        return False
    runtime.before_episode(episode)
    return not runtime.stopped
