"""One lever of issue 30 measured inside training: ``PlantSim.step``'s loop (the
rolling-resistance torques of each robot and the physics step, at every step of a control
period) as one compiled call into Bullet's C API (``amarl_sim/sim/bullet.py``), the rest of
the control loop as it is.

Both loops make the same calls, so one training run can use both: control period by control
period in turn, each period's ``PlantSim.step`` timed by thread CPU time, so that what other
jobs on the machine take falls on both alike (whole runs one after another varied by 20 % and
more here). Per (map, method) group, ``--episodes`` IQL episodes at seed 0: the CPU time per
physics step of each loop, the difference, and the episodes' CPU time per physics step, of
which the difference is the share the lever would save. Beside it, one run with the plain loop
and one with the compiled loop alone, whose records must be the same (every file of the run
folder but the episodes' wall times).

    pip install numba
    python benchmarks/compiled_step.py --episodes 8
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import gzip
import io
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pybullet as p

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import speed  # noqa: E402
from _common import cpu_model, git_commit, python_loop_only, write_results  # noqa: E402

from amarl_sim.experiments import train  # noqa: E402
from amarl_sim.experiments.paper_grid import PAPER_GRID  # noqa: E402
from amarl_sim.sim import bullet as capi  # noqa: E402
from amarl_sim.sim import physics  # noqa: E402

GROUPS = (("C", "amarl"), ("B", "amarl-shield"), ("B", "rl"))


class PlantArrays:
    """A plant's robots as arrays for the compiled calls, in the order of its robots: their
    bodies, wheel joints and the joints' velocity indices, the period's torques, and a row of
    :data:`bullet.STATE_DOUBLES` a robot for :func:`bullet.read_states`."""

    def __init__(self, sim: physics.PlantSim) -> None:
        rbs = list(sim.robots.values())
        self.of, self.n = sim.robots, len(rbs)
        self.handle = capi.client_handle(sim.client, rbs[0].body)
        self.index = {rb.body: i for i, rb in enumerate(rbs)}
        self.bodies = np.array([rb.body for rb in rbs], np.int32)
        self.joints = np.array([rb.wheels for rb in rbs], np.int32)
        self.dofs = np.array([[p.getJointInfo(rb.body, j, physicsClientId=sim.client)[4]
                               for j in rb.wheels] for rb in rbs], np.int32)
        self.torques = np.zeros((len(rbs), 2))
        self.active = np.zeros(len(rbs), np.bool_)
        self.states = np.zeros((len(rbs), capi.STATE_DOUBLES))


def plant_arrays(sim: physics.PlantSim) -> PlantArrays:
    """The plant's :class:`PlantArrays`, made again where its robots were: a build and a
    reset give the plant a new robots dict, and robots are added to it before the first
    step (a check of identity and length, not a tuple of bodies at every call)."""
    arrays = sim.__dict__.get("_capi_arrays")
    if arrays is None or arrays.of is not sim.robots or arrays.n != len(sim.robots):
        arrays = sim.__dict__["_capi_arrays"] = PlantArrays(sim)
    return arrays


def compiled_step(self: physics.PlantSim, n: int = 1) -> None:
    """``PlantSim.step`` with its loop compiled: the same torques, set from the same wheel
    speeds at the start of each control period, and the same steps."""
    every = self.settings.control_every
    done = 0
    while done < n:
        arrays = plant_arrays(self)
        if self.steps % every == 0:
            if self.steps == 0:
                self._first_step()
            self._resist = self._rolling_torques()
            arrays.active[:] = False
            for body, _, (tl, tr) in self._resist:
                i = arrays.index[body]
                arrays.active[i] = True
                arrays.torques[i, 0] = tl
                arrays.torques[i, 1] = tr
        m = min(n - done, every - self.steps % every)
        capi.torque_steps(arrays.handle, arrays.bodies, arrays.dofs, arrays.torques,
                          arrays.active, m)
        self.steps += m
        done += m


class Alternating:
    """``PlantSim.step`` with the plain and the compiled loop in turn, control period by
    control period, each period's time (thread CPU) and steps counted by loop."""

    def __init__(self) -> None:
        self.cpu = {"plain": 0.0, "compiled": 0.0}
        self.steps = {"plain": 0, "compiled": 0}

    def step(self, sim: physics.PlantSim, n: int = 1) -> None:
        every = sim.settings.control_every
        done = 0
        while done < n:
            m = min(n - done, every - sim.steps % every)
            which = "compiled" if (sim.steps // every) % 2 else "plain"
            c = time.thread_time()
            if which == "compiled":
                compiled_step(sim, m)
            else:
                _plain_step(sim, m)
            self.cpu[which] += time.thread_time() - c
            self.steps[which] += m
            done += m


_plain_step = physics.PlantSim.step


@contextlib.contextmanager
def lever(on: bool):
    plain = physics.PlantSim.step
    if on:
        physics.PlantSim.step = compiled_step
    try:
        yield
    finally:
        physics.PlantSim.step = plain


def _records(folder: Path) -> dict[str, bytes]:
    """Every file of a run folder, the episodes' wall times taken out."""
    out = {}
    for f in sorted(folder.rglob("*")):
        if not f.is_file():
            continue
        data = f.read_bytes()
        if f.suffix == ".gz":
            data = gzip.decompress(data)
        text = data.decode(errors="replace")
        name = f.name.removesuffix(".gz")
        if name.endswith(".csv"):
            rows = list(csv.reader(io.StringIO(text, newline="")))
            if rows and "wall_time_s" in rows[0]:
                k = rows[0].index("wall_time_s")
                rows = [r[:k] + r[k + 1:] for r in rows]
            text = "\n".join(",".join(r) for r in rows)
        elif name.endswith(".json"):
            obj = json.loads(text)
            if isinstance(obj, dict):
                for key in [k for k in obj if "wall" in k]:
                    obj.pop(key)
            text = json.dumps(obj, sort_keys=True)
        out[str(f.relative_to(folder))] = text.encode()
    return out


def train_in(world: str, method: str, episodes: int, ctx) -> tuple[float, dict]:
    """One training run of the map's first learner at seed 0 inside context ``ctx`` (a lever
    patched in): the process CPU seconds of its episodes, and its records (:func:`_records`)."""
    learners, fleet = PAPER_GRID[world]
    cpu, orig = [0.0], train.run_episode

    def run_episode(*args, **kwargs):
        c = time.process_time()
        try:
            return orig(*args, **kwargs)
        finally:
            cpu[0] += time.process_time() - c

    with tempfile.TemporaryDirectory() as tmp, ctx:
        train.run_episode = run_episode
        try:
            train.run(train.TrainConfig(world=world, fleet=fleet, learner=learners[0],
                                        method=method, episodes=episodes, seed=0,
                                        out=str(Path(tmp) / "run"), progress=False))
        finally:
            train.run_episode = orig
        return cpu[0], _records(Path(tmp) / "run")


def train_once(world: str, method: str, episodes: int, on: bool) -> tuple[float, dict]:
    """Process CPU seconds of one training run's episodes with the plain or the compiled loop
    alone, and its records."""
    return train_in(world, method, episodes, lever(on))


@contextlib.contextmanager
def _alternating(alt: Alternating):
    plain = physics.PlantSim.step
    physics.PlantSim.step = lambda sim, n=1: alt.step(sim, n)
    try:
        yield
    finally:
        physics.PlantSim.step = plain


def alternate(world: str, method: str, episodes: int) -> dict:
    """One training run with the loops in turn (:class:`Alternating`): each loop's CPU us per
    physics step, and the episodes' CPU us per physics step."""
    alt = Alternating()
    episodes_cpu, _ = train_in(world, method, episodes, _alternating(alt))
    steps = sum(alt.steps.values())
    per = {k: 1e6 * alt.cpu[k] / alt.steps[k] for k in alt.cpu}
    return {"map": world, "method": method, "learner": PAPER_GRID[world][0][0], "steps": steps,
            "step_us": per, "saving_us": per["plain"] - per["compiled"],
            "episode_us": 1e6 * episodes_cpu / steps,
            "share": (per["plain"] - per["compiled"]) / (1e6 * episodes_cpu / steps)}


def run(episodes: int, cpu: int | None) -> dict:
    pinned = speed.pin_to_cpu(cpu)
    load_start = os.getloadavg()
    rows = []
    for world, method in GROUPS:
        _, plain = train_once(world, method, episodes, False)
        _, fast = train_once(world, method, episodes, True)  # also compiles before timing
        row = alternate(world, method, episodes)
        row["same_records"] = plain == fast
        rows.append(row)
        print(f"  {world} {method}: {row['share']:.1%}", file=sys.stderr)
    return {"command": f"python benchmarks/compiled_step.py --episodes {episodes}",
            "commit": git_commit(), "cpu_model": cpu_model(), "cores": os.cpu_count(),
            "pinned": pinned, "python": platform.python_version(), "load_start": load_start,
            "load_end": os.getloadavg(), "episodes": episodes, "rows": rows}


def render(res: dict) -> str:
    la, lb = res["load_start"], res["load_end"]
    lines = [
        "# A lever measured inside training: the step loop compiled",
        "",
        f"`{res['command']}`; {res['cpu_model']}, {res['cores']} cores, {res['pinned']}, "
        f"Python {res['python']}; load average {la[0]:.2f}, {la[1]:.2f}, {la[2]:.2f} at the "
        f"start, {lb[0]:.2f}, {lb[1]:.2f}, {lb[2]:.2f} at the end; commit {res['commit']}.",
        "",
        "`PlantSim.step`'s loop (each robot's rolling-resistance torques and the physics step, "
        "at every step of a control period) as one numba call into Bullet's C API "
        "(`amarl_sim/sim/bullet.py`), the rest of the loop as it is. Per group, "
        f"{res['episodes']} IQL episodes at seed 0 with the two loops in turn, control period "
        "by control period, each period timed by thread CPU time; *same records*: a run with "
        "the plain loop alone and one with the compiled loop alone, every file of the run "
        "folder but the episodes' wall times.",
        "",
        "| map | method | physics steps | `PlantSim.step`, plain: CPU us a step | compiled | "
        "saved | episodes: CPU us a step | share of the episodes saved | same records |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['map']} | {r['method']} | {r['steps']:,} | {r['step_us']['plain']:.1f} | "
            f"{r['step_us']['compiled']:.1f} | {r['saving_us']:.1f} | {r['episode_us']:.1f} | "
            f"**{r['share']:.1%}** | "
            + ("yes, every file" if r["same_records"] else "**NO**") + " |"
        )
    lines.append("")
    return "\n".join(lines)


def command_line(doc: str, stem: str, run_fn, render_fn) -> None:
    """The command line of this benchmark and of ``compiled_reads.py``: ``--episodes``,
    ``--cpu``, ``--out`` (default ``benchmarks/results/<stem>``)."""
    python_loop_only()  # this benchmark times the Python loop's own calls
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / stem))
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: give at least 1")
    res = run_fn(args.episodes, None if args.cpu < 0 else args.cpu)
    write_results(args.out, res, render_fn(res))


if __name__ == "__main__":
    command_line(__doc__, "compiled_step", run, render)
