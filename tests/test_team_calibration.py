"""The team calibration on a tiny world: its statistics, its determinism, its failures."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest
import yaml

from amarl_sim.abstraction.confidence import quantile_ucb
from amarl_sim.abstraction.derive import TeamCalibrationSettings, derive_abstraction
from amarl_sim.abstraction.team import holdout_check, leg_key, mission_seed
from amarl_sim.util.errors import ConfigError

TINY = {
    "name": "tiny",
    "description": "two rooms, two points, one source by the door",
    "outline": [[0, 0], [12, 0], [12, 6], [0, 6]],
    "wall_thickness_m": 0.2,
    "walls": [{"from": [6, 0], "to": [6, 6], "doors": [3.0]}],
    "depot": {"at": [1.5, 3.0]},
    "patrol_points": {"p1": {"at": [4.0, 4.5]}, "p2": {"at": [11.2, 0.8]}},
    "sources": [{"name": "s1", "at": [6.6, 1.0], "strength_gy_per_h_at_1m": 50, "radius_m": 0.5}],
    "mission": {
        "visits_per_point": 2, "max_risk": 0.1, "min_battery_pct": 20, "inspection_s": 2,
        "option_time_limit_s": 60, "mission_time_limit_s": 900,
    },
}
QUICK = TeamCalibrationSettings(
    min_samples=6, holdout_missions=4, batch_missions=2, round_batches=2, max_options=12
)


def plant_of(tmp_path: Path, fleet: str = "runner,runner", **mission):
    """The TINY world (its mission's fields replaced by ``mission``) with ``fleet``."""
    from amarl_sim.plant import load_plant

    data = json.loads(json.dumps(TINY))
    data["mission"].update(mission)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_plant(str(path), fleet, progress=False)


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    def use(name: str) -> None:
        monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / name))

    return use


def test_statistics_bounds_and_provenance(tmp_path, fresh_cache) -> None:
    fresh_cache("one")
    plant = plant_of(tmp_path)
    table, report = derive_abstraction(plant, QUICK, workers=1)
    cache = next(f for f in (tmp_path / "one" / "abstraction").glob("tiny_*.json")
                 if ".table_" not in f.name)
    samples = json.loads(cache.read_text())
    factors = report["mission_factors"]
    rho_e, rho_r = factors["energy"]["runner"]["rho"], factors["risk"]["rho"]
    assert rho_e >= 1.0 and rho_r >= 1.0
    assert samples["short"] == {} and samples["missions"]["holdout"] == 4
    assert len(table.legs) == 6 and len(table.dwell) == 2  # every move of the runner
    for (rtype, a, b), leg in table.legs.items():
        raw = samples["legs"][leg_key(rtype, a, b)]
        assert leg.n == len(raw["e"]) >= 6
        # Per option: the bound recomputed from the samples; per mission: the mean times the
        # type's energy factor and the team's risk factor (from the held-out missions).
        assert leg.energy_pct_ucb == quantile_ucb(raw["e"], 0.95, 0.95).ucb
        assert leg.risk_ucb == quantile_ucb(raw["r"], 0.95, 0.95).ucb
        assert leg.energy_pct == pytest.approx(rho_e * leg.energy_pct_mean, rel=1e-12)
        assert leg.risk == pytest.approx(rho_r * leg.risk_mean, rel=1e-12)
        assert leg.success_prob == 1.0
    assert table.basis.startswith("mean x mission factor (energy: runner ")
    prov = table.provenance
    assert prov["method"] == "team" and prov["fleet"] == "runner,runner"
    assert prov["noise"] == "on" and prov["min_samples"] == 6 and prov["confidence"] == 0.95
    assert report["holdout"]["missions"] == 4
    assert report["holdout"] == holdout_check(table, samples, 0.95)
    # Every held-out option is checked against its entry (the calibration shares).
    shares = report["holdout"]["option_entries_within_bound"]
    assert shares["travel_energy"]["n"] > 0 and 0 <= shares["travel_energy"]["share"] <= 1
    # What the runtime monitor's test assumes of the residuals, measured on the held-out
    # missions: per robot and quantity, the share one mission's options share.
    assert set(report["residual_shares"]) == {"robot_0", "robot_1"}
    for per_robot in report["residual_shares"].values():
        assert set(per_robot) == {"energy_pct", "risk"}
        for st in per_robot.values():
            assert 0 < st["n"] <= 4
            assert st["shared"] is None or 0.0 <= st["shared"] < 1.0
    # The mission seeds depend on kind, batch and index only.
    assert mission_seed(0, "coverage", 1, 0) != mission_seed(0, "holdout", 1, 0)


def test_the_derived_table_is_cached_beside_the_samples(tmp_path, fresh_cache,
                                                        monkeypatch) -> None:
    from amarl_sim.abstraction import derive

    fresh_cache("one")
    plant = plant_of(tmp_path)
    table, report = derive_abstraction(plant, QUICK, workers=1)
    (derived,) = (tmp_path / "one" / "abstraction").glob("tiny_*.table_*.json")
    assert derive_abstraction(plant, QUICK, workers=1) == (table, report)
    data = json.loads(derived.read_text())
    data["report"]["notes"].append("read from the cache")
    derived.write_text(json.dumps(data))
    assert "read from the cache" in derive_abstraction(plant, QUICK, workers=1)[1]["notes"]
    # Other code deriving it: that table is derived again, not read.
    monkeypatch.setattr(derive, "_code_hash", lambda: "changed")
    assert derive_abstraction(plant, QUICK, workers=1) == (table, report)
    assert len(list((tmp_path / "one" / "abstraction").glob("tiny_*.table_*.json"))) == 2


def test_the_samples_do_not_depend_on_the_worker_count(tmp_path, fresh_cache) -> None:
    plant = plant_of(tmp_path)
    tables = []
    for name, workers in (("w1", 1), ("w2", 2)):
        fresh_cache(name)
        tables.append(derive_abstraction(plant, QUICK, workers=workers)[0])
    assert tables[0].to_json() == tables[1].to_json()


def test_a_leg_that_always_fails_is_left_out(tmp_path, fresh_cache) -> None:
    # p2 is a 10 m drive from the dock and an 8 m one from p1, and a 2 s inspection: in a
    # 10.5 s option budget it never completes (p1, 3.3 m away, does).
    fresh_cache("fail")
    plant = plant_of(tmp_path, option_time_limit_s=10.5)
    table, report = derive_abstraction(plant, QUICK, workers=1)
    stats = report["statistics"]["legs"][leg_key("runner", "depot", "p2")]["success"]
    assert stats["failures"] >= 6 and stats["p"] == 0.0
    assert "option time limit" in stats["reasons"]
    assert not table.serves("runner", "p2") and table.serves("runner", "p1")
    assert any("does not serve p2" in n for n in report["notes"])
    assert report["provenance"]["rounds"] <= 6  # it stopped asking for p2 once it knew
    # The held-out missions, after the coverage, deal p2 to nobody: no robot can serve it.
    cache = next(f for f in Path(os.environ["AMARL_CACHE_DIR"], "abstraction").glob("tiny_*.json")
                 if ".table_" not in f.name)
    held_out = json.loads(cache.read_text())["holdout"]
    assert len(held_out) == 4 and not any(
        o[1] == "p2" for m in held_out for r in m["robots"].values() for o in r["options"]
    )


def test_too_few_held_out_missions_is_a_named_error(tmp_path, fresh_cache) -> None:
    fresh_cache("few")
    with pytest.raises(ConfigError, match="holdout_missions"):
        derive_abstraction(plant_of(tmp_path), dataclasses.replace(QUICK, holdout_missions=1),
                           workers=1)


def test_noise_off_calibrates_the_deterministic_plant(tmp_path, fresh_cache) -> None:
    fresh_cache("off")
    plant = plant_of(tmp_path)
    settings = TeamCalibrationSettings(
        min_samples=3, holdout_missions=4, batch_missions=2, round_batches=2, max_options=8,
        noise=False,
    )
    table, _ = derive_abstraction(plant, settings, workers=1)
    assert table.provenance["noise"] == "off"
    assert os.environ["AMARL_CACHE_DIR"].endswith("off")


def test_coverage_samples_are_one_per_robot_entry_and_mission(tmp_path, fresh_cache) -> None:
    # Two samples of one leg from one robot's mission share the mission's draws (rolling
    # resistance, battery capacity, source strengths): the bounds assume independent samples.
    fresh_cache("once")
    plant = plant_of(tmp_path)
    derive_abstraction(plant, QUICK, workers=1)
    cache = next(f for f in Path(os.environ["AMARL_CACHE_DIR"], "abstraction").glob("tiny_*.json")
                 if ".table_" not in f.name)
    raw = json.loads(cache.read_text())
    most = raw["missions"]["coverage"] * 2  # two robots of the type
    for entry in raw["legs"].values():
        assert len(entry["e"]) + len(entry["fail"]) + len(entry["cut"]) <= most
    for entry in raw["dwell"].values():
        assert len(entry["e"]) <= most
    assert min(len(entry["e"]) for entry in raw["legs"].values()) >= QUICK.min_samples


def _samples(cache: Path) -> dict:
    """The calibration's samples in ``cache``, less its wall times."""
    (f,) = [f for f in (cache / "abstraction").glob("tiny_*.json") if ".table_" not in f.name]
    data = json.loads(f.read_text())
    data.pop("wall_s")
    for rec in data["holdout"]:
        rec.pop("wall_s", None)
    return data


@pytest.mark.parametrize("workers", [1, 2])
def test_a_stopped_calibration_goes_on_to_the_same_samples(tmp_path, fresh_cache, monkeypatch,
                                                           workers) -> None:
    from amarl_sim.abstraction import team

    plant = plant_of(tmp_path)
    fresh_cache("whole")
    whole = derive_abstraction(plant, QUICK, workers=1)
    run_job, jobs = team.run_job, []

    def counted(*args):
        jobs.append(args[-1])
        return run_job(*args)

    monkeypatch.setattr(team, "run_job", counted)
    fresh_cache("counted")
    derive_abstraction(plant, QUICK, workers=1)
    kinds = [j.kind for j in jobs]
    assert "coverage" in kinds and kinds[-1] == "holdout"
    # Stopped in the first coverage round, after it, and before the last held-out job.
    for stop_at in (1, kinds.index("holdout"), len(jobs) - 1):
        fresh_cache(f"stopped_{stop_at}_{workers}")
        calls = []

        def stopping(*args, stop_at=stop_at, calls=calls):
            calls.append(args[-1])
            if len(calls) > stop_at:
                raise KeyboardInterrupt
            return run_job(*args)

        monkeypatch.setattr(team, "run_job", stopping)
        with pytest.raises(KeyboardInterrupt):
            derive_abstraction(plant, QUICK, workers=1)
        kept = list((tmp_path / f"stopped_{stop_at}_{workers}" / "abstraction").glob(
            "*.partial.json"))
        # Kept from the end of the first round on (a round is merged when all of it is done).
        assert len(kept) == (stop_at >= kinds.index("holdout"))
        # Gone on from on worker processes too (they run the module's own run_job).
        monkeypatch.setattr(team, "run_job", counted if workers == 1 else run_job)
        jobs.clear()
        again = derive_abstraction(plant, QUICK, workers=workers)
        assert again[0].to_json() == whole[0].to_json()
        assert _samples(tmp_path / f"stopped_{stop_at}_{workers}") == _samples(tmp_path / "whole")
        assert not any(f.exists() for f in kept)
        if workers == 1 and kept:  # the jobs done before the stop are not run again
            assert len(jobs) < len(kinds)
