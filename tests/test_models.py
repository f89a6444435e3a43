"""Battery and dose formulas against hand-computed values, and energy from the physics."""

from __future__ import annotations

import math

import pytest

from amarl_sim.models.battery import Battery, drive_power_w, electrical_power_w
from amarl_sim.models.radiation import DoseMeter, Source, dose_rate_gy_per_s

S = Source("s", (0.0, 0.0), strength_gy_per_h_at_1m=360.0, radius_m=0.5)


def test_parked_robot_dose_is_inverse_square() -> None:
    # 360 Gy/h at 1 m = 0.1 Gy/s at 1 m; at 2 m a quarter of it; shield 0.5; 40 s.
    meter = DoseMeter([S], shielding=0.5, damage_dose_gy=10.0)
    meter.start(2.0, 0.0)
    for _ in range(400):
        meter.advance(2.0, 0.0, 0.1)
    expected = 0.1 / 4 * 0.5 * 40
    assert meter.dose_gy == pytest.approx(expected, rel=1e-12)
    assert meter.risk == pytest.approx(expected / 10.0, rel=1e-12)


def test_near_field_cap_and_superposition() -> None:
    assert dose_rate_gy_per_s(0.1, 0.0, [S]) == pytest.approx(0.1 / 0.25)
    two = [S, Source("t", (4.0, 0.0), 360.0, 0.5)]
    assert dose_rate_gy_per_s(2.0, 0.0, two) == pytest.approx(2 * 0.1 / 4)


def test_dose_along_a_straight_pass_matches_the_integral() -> None:
    # Passing a source at closest distance b with speed v from -L to L:
    # dose = (S / (v b)) * 2 atan(L / b), which tends to S pi / (v b).
    meter = DoseMeter([S], shielding=1.0, damage_dose_gy=1.0)
    v, b, dt = 1.0, 2.0, 0.01
    x = -400.0
    meter.start(x, b)
    while x < 400.0:
        x += v * dt
        meter.advance(x, b, dt)
    assert meter.dose_gy == pytest.approx(0.1 / (v * b) * 2 * math.atan(400.0 / b), rel=1e-6)


def test_battery_model() -> None:
    # Only positive wheel power draws: (2 N m x 10 rad/s) / 0.8 = 25 W; the braking wheel 0.
    assert drive_power_w((2.0, -1.0), (10.0, 10.0), 0.8) == pytest.approx(25.0)
    assert electrical_power_w(25.0, 20.0, 30.0, inspecting=True) == 75.0
    assert electrical_power_w(25.0, 20.0, 30.0, inspecting=False) == 45.0
    b = Battery(capacity_j=3600.0)
    b.draw(75.0, 24.0)  # 1800 J of 3600 J
    assert b.used_pct == pytest.approx(50.0) and b.left_pct == pytest.approx(50.0)
    b.draw(100.0, 18.0)
    assert b.empty and b.left_pct == 0.0


def _straight_drive_energy(rtype_name: str, seconds: float = 8.0):
    from amarl_sim import assets
    from amarl_sim.fleet import load_robot_types
    from amarl_sim.sim.physics import PlantSim
    from amarl_sim.world import load_world

    world = load_world(assets.world_path("B"), check_reachability=False)
    rtype = load_robot_types(assets.fleet_file_path())[rtype_name]
    with PlantSim(world) as sim:
        sim.add_robot("r", rtype, 2.0, 11.0, 0.0)
        w = rtype.max_wheel_speed_radps
        mech = 0.0
        dt = sim.settings.dt_s
        x0 = None
        for k in range(int(seconds / dt)):
            sim.set_wheels("r", w, w)
            sim.step()
            if k * dt >= 2.0:  # after the start-up transient
                x0 = x0 if x0 is not None else sim.pose("r")[:2]
                wl, wr, tl, tr = sim.wheel_power_terms("r")
                mech += (wl * tl + wr * tr) * dt
        distance = math.dist(sim.pose("r")[:2], x0)
    return rtype, mech / (seconds - 2.0), distance, w


@pytest.mark.parametrize("name", ["runner", "scutum"])
def test_straight_drive_power_matches_the_resistances(name: str) -> None:
    # At constant speed the motors only overcome the drivetrain damping (2 d w^2) and the
    # wheels' rolling resistance (arm x half the weight x w each: the free-rolling casters
    # carry next to nothing). The motors' torque must say so: a solver that has not
    # converged them, or rolling resistance missing from the dynamics, would not.
    rtype, power, distance, w = _straight_drive_energy(name)
    damping = 2 * rtype.wheel_joint_damping_nms * w**2
    full = damping + rtype.rolling_friction_m * rtype.mass_kg * 9.81 * w
    assert power == pytest.approx(full, rel=0.02)
    assert distance == pytest.approx(
        rtype.max_speed_mps * 6.0, rel=0.08
    )  # wheel slip on the caster-loaded chassis


def test_scutum_draws_more_per_metre_than_runner() -> None:
    r, pr, dr, _ = _straight_drive_energy("runner")
    s, ps, ds, _ = _straight_drive_energy("scutum")
    per_m_runner = (pr / r.motor_efficiency + r.idle_power_w) * 6.0 / dr
    per_m_scutum = (ps / s.motor_efficiency + s.idle_power_w) * 6.0 / ds
    assert per_m_scutum > 1.3 * per_m_runner


def test_physics_settings_name_the_solver_choices() -> None:
    from amarl_sim.sim.physics import PhysicsSettings

    with pytest.raises(ValueError, match=r"\['dantzig', 'si'\]"):
        PhysicsSettings(solver="pgs")
    with pytest.raises(ValueError, match="control_hz must divide"):
        PhysicsSettings(physics_hz=30, control_hz=20)


def test_choosing_the_solver_prints_nothing(capfd) -> None:
    # Bullet announces a solver change on the C stdout; a run's output must stay its own.
    from amarl_sim import assets
    from amarl_sim.sim.physics import PlantSim
    from amarl_sim.world import load_world

    world = load_world(assets.world_path("C"), check_reachability=False)
    with PlantSim(world) as sim:
        sim.reset()
    out, _ = capfd.readouterr()
    assert "Solver" not in out and "solver" not in out


def test_a_control_period_steps_the_same_in_one_call_or_several() -> None:
    # Rolling resistance is set at the start of each control period and held for it: a
    # benchmark that steps one physics step at a time must see the physics training sees.
    from amarl_sim import assets
    from amarl_sim.fleet import load_robot_types
    from amarl_sim.sim.physics import PlantSim
    from amarl_sim.world import load_world

    world = load_world(assets.world_path("B"), check_reachability=False)
    rtype = load_robot_types(assets.fleet_file_path())["scutum"]
    poses = []
    for split in (False, True):
        with PlantSim(world) as sim:
            sim.add_robot("r", rtype, 2.0, 11.0, 0.0)
            every = sim.settings.control_every
            assert every > 1
            for k in range(60):
                sim.set_wheels("r", 4.0, 3.0 + (k % 7) * 0.3)
                if split:
                    for _ in range(every):
                        sim.step(1)
                else:
                    sim.step(every)
            poses.append((sim.pose("r"), sim.wheel_power_terms("r")))
    assert poses[0] == poses[1]


def test_the_models_stand_on_their_own() -> None:
    # The pure models sit below the world: they import nothing of the package but each other
    # and the utilities (STYLE: the data flows one way).
    import ast
    from pathlib import Path

    models = Path(__file__).resolve().parents[1] / "amarl_sim" / "models"
    allowed = ("amarl_sim.models", "amarl_sim.util")
    for path in sorted(models.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = (
                [node.module or ""] if isinstance(node, ast.ImportFrom)
                else [a.name for a in node.names] if isinstance(node, ast.Import) else []
            )
            for name in names:
                if name.startswith("amarl_sim"):
                    assert name.startswith(allowed), f"{path.name} imports {name}"
