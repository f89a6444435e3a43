"""One lever of issue 30 measured inside training: the control tick's reads (every robot's
pose, and its wheels' joint states for the energy, the brake and the rolling resistance) as
one compiled call into Bullet's C API per tick (``amarl_sim/sim/bullet.py``), one state
request per robot, the values handed to the tick's Python as floats; the rest as it is.

The reads change nothing in the plant, so one training run can use both ways: tick by tick in
turn, each tick (``MissionSim._control_tick``) timed by thread CPU time, so that what other
jobs on the machine take falls on both alike. Per (map, method) group, ``--episodes`` IQL
episodes at seed 0: the CPU time per tick of each way, the difference, and its share of the
episodes' CPU time. Beside it, one run with the plain reads alone and one with the compiled
reads alone, whose records must be the same (every file of the run folder but the episodes'
wall times).

    pip install numba
    python benchmarks/compiled_reads.py --episodes 8
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import compiled_step  # noqa: E402
import speed  # noqa: E402
from _common import cpu_model, git_commit  # noqa: E402

from amarl_sim.experiments.paper_grid import PAPER_GRID  # noqa: E402
from amarl_sim.sim import bullet as capi  # noqa: E402
from amarl_sim.sim import mission, physics  # noqa: E402

GROUPS = compiled_step.GROUPS
_plain_poses = physics.PlantSim.poses
_plain_tick = mission.MissionSim._control_tick


def compiled_poses(self: physics.PlantSim) -> dict[str, tuple[float, float, float]]:
    """``PlantSim.poses`` from one compiled read of every robot, which also leaves each
    robot's wheel states for this step where they were not read yet (as ``_wheel_states``
    would read them later in the tick: nothing between changes them)."""
    arrays = compiled_step.plant_arrays(self)
    capi.read_states(arrays.handle, arrays.bodies, arrays.joints, arrays.states)
    atan2, steps, out = math.atan2, self.steps, {}
    for (rid, rb), row in zip(self.robots.items(), arrays.states.tolist(), strict=True):
        x, y, z, w = row[3:7]
        out[rid] = (row[0], row[1], atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
        if rb.read_step != steps:
            rb.wheel_states = ((row[7], row[8], tuple(row[9:15]), row[15]),
                               (row[16], row[17], tuple(row[18:24]), row[24]))
            rb.read_step = steps
    return out


class Alternating:
    """The tick with the plain and the compiled reads in turn, tick by tick, each tick's time
    (thread CPU) counted by way."""

    def __init__(self) -> None:
        self.cpu = {"plain": 0.0, "compiled": 0.0}
        self.ticks = {"plain": 0, "compiled": 0}
        self.n = 0

    def tick(self, ms: mission.MissionSim) -> list:
        which = "compiled" if self.n % 2 else "plain"
        self.n += 1
        physics.PlantSim.poses = compiled_poses if which == "compiled" else _plain_poses
        c = time.thread_time()
        try:
            return _plain_tick(ms)
        finally:
            self.cpu[which] += time.thread_time() - c
            self.ticks[which] += 1


@contextlib.contextmanager
def patched(poses=None, tick=None):
    try:
        if poses is not None:
            physics.PlantSim.poses = poses
        if tick is not None:
            mission.MissionSim._control_tick = tick
        yield
    finally:
        physics.PlantSim.poses = _plain_poses
        mission.MissionSim._control_tick = _plain_tick


def run(episodes: int, cpu: int | None) -> dict:
    pinned = speed.pin_to_cpu(cpu)
    load_start = os.getloadavg()
    rows = []
    for world, method in GROUPS:
        _, plain = compiled_step.train_in(world, method, episodes, patched())
        _, fast = compiled_step.train_in(world, method, episodes, patched(poses=compiled_poses))
        alt = Alternating()
        episodes_cpu, _ = compiled_step.train_in(
            world, method, episodes, patched(tick=lambda ms, alt=alt: alt.tick(ms)))
        per = {k: 1e6 * alt.cpu[k] / alt.ticks[k] for k in alt.cpu}
        ticks = sum(alt.ticks.values())
        saving = per["plain"] - per["compiled"]
        rows.append({"map": world, "method": method, "learner": PAPER_GRID[world][0][0],
                     "ticks": ticks, "tick_us": per, "saving_us": saving,
                     "episode_us_per_tick": 1e6 * episodes_cpu / ticks,
                     "share": saving * ticks / (1e6 * episodes_cpu),
                     "same_records": plain == fast})
        print(f"  {world} {method}: {rows[-1]['share']:.1%}", file=sys.stderr)
    return {"command": f"python benchmarks/compiled_reads.py --episodes {episodes}",
            "commit": git_commit(), "cpu_model": cpu_model(), "cores": os.cpu_count(),
            "pinned": pinned, "python": platform.python_version(), "load_start": load_start,
            "load_end": os.getloadavg(), "episodes": episodes, "rows": rows}


def render(res: dict) -> str:
    la, lb = res["load_start"], res["load_end"]
    lines = [
        "# A lever measured inside training: the tick's reads compiled",
        "",
        f"`{res['command']}`; {res['cpu_model']}, {res['cores']} cores, {res['pinned']}, "
        f"Python {res['python']}; load average {la[0]:.2f}, {la[1]:.2f}, {la[2]:.2f} at the "
        f"start, {lb[0]:.2f}, {lb[1]:.2f}, {lb[2]:.2f} at the end; commit {res['commit']}.",
        "",
        "Every robot's pose and wheel states read by one numba call into Bullet's C API per "
        "control tick (`amarl_sim/sim/bullet.py`, one state request per robot), handed to "
        "the tick's Python as floats; the rest of the loop as it is. Per group, "
        f"{res['episodes']} IQL episodes at seed 0 with the two ways in turn, tick by tick, "
        "each tick timed by thread CPU time; *same records*: a run with the plain reads alone "
        "and one with the compiled reads alone, every file of the run folder but the episodes' "
        "wall times.",
        "",
        "| map | method | ticks | tick, plain: CPU us | compiled reads | saved | episodes: CPU "
        "us a tick | share of the episodes saved | same records |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['map']} | {r['method']} | {r['ticks']:,} | {r['tick_us']['plain']:.1f} | "
            f"{r['tick_us']['compiled']:.1f} | {r['saving_us']:.1f} | "
            f"{r['episode_us_per_tick']:.1f} | **{r['share']:.1%}** | "
            + ("yes, every file" if r["same_records"] else "**NO**") + " |"
        )
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    compiled_step.command_line(__doc__, "compiled_reads", run, render)
