"""amarl_sim/sim/bullet.py: Bullet's C API called from numba on a pybullet client drives the
plant float for float as pybullet's own calls do, reads what pybullet reads, and a handle is
refused where it is not the client's; the levers of benchmarks/compiled_step.py and
compiled_reads.py leave a rollout as the plain loop makes it.

The compiled loop is what benchmarks/compiled_floor.py times against pybullet's Python API
(issue 30's floor); a loop that stepped a different plant, or the same plant differently, would
make its figures meaningless.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

pytest.importorskip("numba")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import compiled_floor  # noqa: E402
import speed  # noqa: E402

from amarl_sim.plant import load_plant  # noqa: E402
from amarl_sim.sim import bullet as capi  # noqa: E402


@pytest.fixture(scope="module")
def plant():
    return load_plant("C", "runner,runner")


def _cfg() -> speed.SpeedConfig:
    return speed.SpeedConfig(world="C", fleet="runner,runner", profile=False, cpu=None)


def test_compiled_loop_steps_the_plant_as_pybullet_calls_do(plant):
    steps = 240
    ref = compiled_floor.Loop(plant, _cfg())
    try:
        ref.pybullet_calls(steps)
        want = ref.state()
    finally:
        ref.close()
    for one_read in (False, True):
        loop = compiled_floor.Loop(plant, _cfg())
        try:
            before = loop.state()
            loop.compiled_calls(steps, one_read=one_read)
            got = loop.state()
        finally:
            loop.close()
        assert got != before  # the robots moved
        assert got == want  # every pose, speed and wheel state, float for float


def test_compiled_reads_are_pybullet_reads(plant):
    loop = compiled_floor.Loop(plant, _cfg())
    try:
        loop.raw(30)
        pose = np.zeros(7)
        for body, *_ in loop.rows:
            capi.read_pose(loop.handle, body, pose)
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=loop.client)
            assert tuple(pose) == pos + orn
    finally:
        loop.close()


def test_a_handle_is_checked_against_the_client(plant, monkeypatch):
    a = compiled_floor.Loop(plant, _cfg())
    b = compiled_floor.Loop(plant, _cfg(), turning=True)
    try:
        b.raw(60)  # b's robots have turned; a's stand where they were placed
        body = a.rows[0][0]
        assert b.rows[0][0] == body  # both plants load their bodies in the same order
        # A table one slot off gives client a the handle of client b: its read of the same
        # body id is b's turned robot, not the pose pybullet reads in a.
        monkeypatch.setattr(capi, "_table", capi._table + 8 * (b.client - a.client))
        with pytest.raises(RuntimeError, match="not the same client"):
            capi.client_handle(a.client, body)
    finally:
        a.close()
        b.close()


def test_one_compiled_read_gives_the_pose_and_wheel_states_pybullet_reads(plant):
    loop = compiled_floor.Loop(plant, _cfg(), turning=True)
    try:
        loop.raw(45)
        out = np.zeros((len(loop.rows), capi.STATE_DOUBLES))
        capi.read_states(loop.handle, loop.bodies, loop.joints, out)
        for row, (body, wheels, *_) in zip(out.tolist(), loop.rows, strict=True):
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=loop.client)
            assert tuple(row[:7]) == pos + orn
            for k, st in enumerate(p.getJointStates(body, wheels, physicsClientId=loop.client)):
                mine = row[7 + 9 * k: 16 + 9 * k]
                assert (mine[0], mine[1], tuple(mine[2:8]), mine[8]) == st
    finally:
        loop.close()


def test_the_compiled_step_loop_and_reads_leave_a_rollout_as_the_plain_ones(plant):
    """benchmarks/compiled_step.py's and compiled_reads.py's levers patched in: a short
    noisy rollout on Map C ends with every robot's record the same, float for float."""
    import compiled_reads
    import compiled_step

    from amarl_sim.sim import physics
    from amarl_sim.sim.mission import run_routes

    routes = {"robot_0": ["p1", "depot"], "robot_1": ["p2", "depot"]}

    def rollout():
        return run_routes(plant.world, plant.fleet, plant.option_paths, routes, noise=True,
                          seed=3, compiled=False)  # the levers patch the Python loop

    want = rollout()
    plain_step = physics.PlantSim.step
    try:
        physics.PlantSim.step = compiled_step.compiled_step
        with compiled_reads.patched(poses=compiled_reads.compiled_poses):
            got = rollout()
    finally:
        physics.PlantSim.step = plain_step
    want.pop("wall_time_s", None)
    got.pop("wall_time_s", None)
    assert got == want


def test_the_client_table_is_found_with_other_clients_connected(plant, monkeypatch):
    """The table is searched afresh with three other clients connected, two of them then
    gone: each plant's handle is its own client's (the full suite's worker processes hold
    clients of other tests)."""
    extra = [p.connect(p.DIRECT) for _ in range(3)]
    try:
        monkeypatch.setattr(capi, "_table", None)
        loops = [compiled_floor.Loop(plant, _cfg())]
        p.disconnect(extra.pop(0))
        p.disconnect(extra.pop(0))
        loops.append(compiled_floor.Loop(plant, _cfg(), turning=True))
        try:
            loops[1].raw(30)
            for loop in loops:
                pose = np.zeros(7)
                capi.read_pose(loop.handle, loop.rows[0][0], pose)
                pos, orn = p.getBasePositionAndOrientation(loop.rows[0][0],
                                                           physicsClientId=loop.client)
                assert tuple(pose) == pos + orn
            assert loops[0].handle != loops[1].handle
        finally:
            for loop in loops:
                loop.close()
    finally:
        for c in extra:
            p.disconnect(c)
