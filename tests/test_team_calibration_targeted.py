"""The targeted team calibration: a first pass over every entry, then the entries of the
allocation it chooses topped up; the rest provisional, and refused wherever a claim would rest
on them. The full mode stays what it was (its keys, its records)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from test_team_calibration import plant_of

from amarl_sim.abstraction import derive, team
from amarl_sim.abstraction.derive import TeamCalibrationSettings, derive_abstraction, model_figures
from amarl_sim.abstraction.team import (
    allocation_entries,
    calibrate_team,
    calibrated_part,
    provisional_entries,
    require_calibrated,
)
from amarl_sim.synthesis.targeted import allocation_chooser
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import DEPOT

# One robot of each type on the tiny world, a round of one mission (a robot adds at most one
# sample to an entry per mission), 2 samples first and 8 in full: the Scutum takes both points,
# and the Runner's entries it does not drive on its way stay provisional.
TARGETED = TeamCalibrationSettings(
    min_samples=8, holdout_missions=4, batch_missions=1, round_batches=1, max_options=6,
    mode="targeted", first_samples=2,
)


def _plant(tmp_path: Path):
    return plant_of(tmp_path, "runner,scutum")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    def use(name: str) -> Path:
        monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / name))
        return tmp_path / name

    return use


def _samples(folder: Path) -> dict:
    (raw,) = [f for f in (folder / "abstraction").glob("tiny_*.json")
              if ".table_" not in f.name and ".partial" not in f.name]
    data = json.loads(raw.read_text())
    data.pop("wall_s")
    return data


def _tries(samples: dict, key: str) -> int:
    kind = "legs" if ">" in key else "dwell"
    entry = samples[kind].get(key, {})
    return len(entry.get("e", [])) + len(entry.get("fail", []))


def test_the_full_mode_keeps_its_settings_record_and_cache_keys(plant_c, monkeypatch) -> None:
    full = TeamCalibrationSettings()
    assert full.record() == {
        "confidence": 0.95, "min_samples": 30, "holdout_missions": 100, "return_prob": 0.25,
        "batch_missions": 2, "round_batches": 8, "max_rounds": 30, "max_options": 40,
        "energy_cap_pct": 90.0, "risk_cap": 0.8,
        "model_margin": 1.3, "seed": 0, "noise": True,
    }
    # Map C's calibration entry as cached before the targeted mode existed (the key it had
    # then, 0b199c83dbcee959, with derive.DERIVATION_VERSION 4 in place of 3).
    assert derive._cache_key(plant_c, full) == "798e3dfb954745f1"
    with monkeypatch.context() as m:
        m.setattr(derive, "DERIVATION_VERSION", 3)
        assert derive._cache_key(plant_c, full) == "0b199c83dbcee959"
    targeted = dataclasses.replace(full, mode="targeted")
    assert targeted.record()["mode"] == "targeted"
    assert derive._cache_key(plant_c, targeted) != derive._cache_key(plant_c, full)
    # What chooses the allocation is part of the key too.
    other = dataclasses.replace(targeted, target_encoding="compositional")
    assert derive._cache_key(plant_c, other) != derive._cache_key(plant_c, targeted)
    with pytest.raises(ValueError, match="mode must be one of full, targeted"):
        TeamCalibrationSettings(mode="some")


def test_targeted_tops_up_the_allocations_entries_and_leaves_the_rest_provisional(
        tmp_path, cache) -> None:
    from amarl_sim.experiments.synth import synthesise_plant

    folder = cache("targeted")
    plant = _plant(tmp_path)
    result = synthesise_plant(plant, tmp_path / "out", calibration=TARGETED, workers=1)
    # from the cache
    table, report = derive_abstraction(plant, TARGETED, workers=1, chooser=allocation_chooser)
    samples = _samples(folder)
    rec = samples["targeted"]
    assert rec == table.provenance["targeted"] and rec["converged"]
    assert rec["first_samples"] == 2 and rec["full_samples"] == 8
    # The allocation synth gives on the final table is the one the calibration chose last.
    chosen = {rid: (r["type"], tuple(r["points"])) for rid, r in rec["allocation"].items()}
    assert chosen == {r.robot_id: (r.robot_type, tuple(r.points))
                      for r in result.allocation.robots}
    want_legs, want_dwell = allocation_entries(chosen.values())
    assert want_legs and want_dwell
    for key in want_legs | want_dwell:  # every entry the allocation and its mask can use
        assert _tries(samples, key) >= 8, key
    provisional = rec["provisional"]["legs"] + rec["provisional"]["dwell"]
    assert provisional  # the test means something: some entries were spared
    every_legs, every_dwell = team.entries(["runner", "scutum"], list(plant.world.locations))
    for key in every_legs | every_dwell:
        assert (key in provisional) == (key not in want_legs | want_dwell
                                        and _tries(samples, key) < 8), key
    for key in provisional:
        assert _tries(samples, key) >= 2, key  # the first pass's samples
    assert any("provisional" in note for note in report["notes"])
    claim = result.allocation.claim
    assert f"the table's {len(provisional)} other entries are provisional" in " ".join(
        claim["why"])
    written = json.loads((tmp_path / "out" / "abstraction.json").read_text())
    assert written["provenance"]["targeted"]["provisional"] == rec["provisional"]


def test_a_provisional_entry_is_refused_where_a_claim_would_rest_on_it(tmp_path, cache) -> None:
    from amarl_sim.synthesis.checks import check_allocation_table

    cache("refused")
    plant = _plant(tmp_path)
    table, _ = derive_abstraction(plant, TARGETED, workers=1, chooser=allocation_chooser)
    prov_legs, prov_dwell = provisional_entries(table)
    rtype, point = sorted(prov_dwell)[0]  # an inspection no chosen allocation used
    robots = [("runner", ()), ("scutum", ())]
    robots[[t for t, _ in robots].index(rtype)] = (rtype, (point,))
    with pytest.raises(ConfigError, match=f"provisional.*{rtype}:{point}") as err:
        require_calibrated(table, robots, "allocation.json")
    assert "--calibration targeted" in err.value.fix
    require_calibrated(table, [(t, ()) for t, _ in robots], "allocation.json")  # no entries
    # A run given such an allocation (--allocation) is refused before the shield is made.
    (tmp_path / "abstraction.json").write_text(table.to_json())
    alloc = {"robots": [{"robot_id": rid, "robot_type": t, "points": list(pts)}
                        for (rid, _), (t, pts) in zip(table.robots, robots, strict=True)]}
    with pytest.raises(ConfigError, match="provisional"):
        check_allocation_table(tmp_path / "abstraction.json", alloc, "allocation.json")
    # What a synthesis at runtime may choose from: the calibrated entries only, a type serving
    # a point with both depot legs and the inspection or not at all.
    part = calibrated_part(table)
    assert not provisional_entries(part)[0] and not provisional_entries(part)[1]
    assert not (set(part.legs) & prov_legs) and not (set(part.dwell) & prov_dwell)
    assert (rtype, point) not in part.dwell and (rtype, DEPOT, point) not in part.legs
    assert set(part.dwell) == set(table.dwell) - prov_dwell
    plain = dataclasses.replace(table, provenance={})  # any other table: itself
    assert calibrated_part(plain) is plain and provisional_entries(plain) == (set(), set())
    # The monitor's re-synthesis synthesises on that part, and its shield is made of it.
    from amarl_sim.runtime.adapt import TableChange, synthesise_change

    res = synthesise_change(TableChange(table, (), (), "a test"))
    assert res.change.table == part and res.feasible
    require_calibrated(table, ((r.robot_type, r.points) for r in res.allocation.robots), "re")


def test_the_loop_goes_on_until_the_allocation_it_chooses_is_calibrated(tmp_path) -> None:
    plant = _plant(tmp_path)
    first = {"robot_0": ("runner", ("p1",)), "robot_1": ("scutum", ("p2",))}
    then = {"robot_0": ("runner", ("p2",)), "robot_1": ("scutum", ("p1",))}
    calls = []

    def choose(samples):
        calls.append(json.dumps(samples["legs"], sort_keys=True))
        return first if len(calls) == 1 else then

    samples = calibrate_team(plant, TARGETED, model_figures(plant), choose=choose)
    rec = samples["targeted"]
    assert [it["allocation"]["robot_0"]["points"] for it in rec["iterations"]] == [
        ["p1"], ["p2"], ["p2"]]
    assert rec["converged"] and len(calls) == 3
    assert [it["rounds"] > 0 for it in rec["iterations"]] == [True, True, False]
    assert len(set(calls)) == 3  # each choice saw more samples than the one before
    for alloc in (first, then):  # both allocations' entries topped up
        legs, dwell = allocation_entries(alloc.values())
        assert all(_tries(samples, k) >= 8 for k in legs | dwell)
    assert samples["short"] == {}
    # No safe allocation on the table so far: every entry is topped up.
    samples = calibrate_team(plant, TARGETED, model_figures(plant), choose=lambda s: None)
    assert samples["targeted"]["provisional"] == {"legs": [], "dwell": []}
    assert samples["targeted"]["allocation"] is None and samples["targeted"]["converged"]
    with pytest.raises(ValueError, match="needs choose"):
        calibrate_team(plant, TARGETED, model_figures(plant))


def test_a_stopped_targeted_calibration_goes_on_to_the_same_samples(tmp_path, cache,
                                                                    monkeypatch) -> None:
    plant = _plant(tmp_path)
    cache("whole")
    whole = derive_abstraction(plant, TARGETED, workers=1, chooser=allocation_chooser)
    run_job, jobs = team.run_job, []

    def counted(*args):
        jobs.append(args[-1])
        return run_job(*args)

    monkeypatch.setattr(team, "run_job", counted)
    cache("counted")
    derive_abstraction(plant, TARGETED, workers=1, chooser=allocation_chooser)
    kinds = [j.kind for j in jobs]
    top_up = max(i for i, k in enumerate(kinds) if k == "holdout") + 1  # the first after them
    assert kinds[top_up] == "coverage"
    # Stopped in the top-up, after the held-out missions were merged.
    folder = cache("stopped")
    calls = []

    def stopping(*args):
        calls.append(args[-1])
        if len(calls) > top_up:
            raise KeyboardInterrupt
        return run_job(*args)

    monkeypatch.setattr(team, "run_job", stopping)
    with pytest.raises(KeyboardInterrupt):
        derive_abstraction(plant, TARGETED, workers=1, chooser=allocation_chooser)
    (kept,) = (folder / "abstraction").glob("*.partial.json")
    assert json.loads(kept.read_text())["targeted"]["holdout_merged"]
    monkeypatch.setattr(team, "run_job", counted)
    jobs.clear()
    again = derive_abstraction(plant, TARGETED, workers=1, chooser=allocation_chooser)
    assert again[0].to_json() == whole[0].to_json()
    assert _samples(folder) == _samples(tmp_path / "whole")
    assert len(jobs) == len(kinds) - top_up  # only what was left was run


def test_synth_and_the_api_ask_for_the_targeted_mode_with_their_encoding_and_rule(
        plant_c, monkeypatch) -> None:
    import amarl_sim.experiments.synth as synth_module
    from amarl_sim import api, cli

    seen = []

    def stub(plant, out, select="min-risk", encoding="allocation", calibration=None, **_):
        seen.append(calibration)
        raise KeyboardInterrupt  # the settings are what is looked at

    monkeypatch.setattr(synth_module, "synthesise_plant", stub)
    monkeypatch.setattr("amarl_sim.plant.load_plant", lambda *a, **k: plant_c)
    for argv in (["synth", "C", "--calibration", "targeted", "--encoding", "compositional",
                  "--select", "min-energy"], ["synth", "C"]):
        args = cli.build_parser().parse_args(argv)
        with pytest.raises(KeyboardInterrupt):
            cli.cmd_synth(args)
    assert seen[0] == TeamCalibrationSettings(mode="targeted", target_encoding="compositional",
                                              target_select="min-energy")
    assert seen[1] == TeamCalibrationSettings()  # the default: the full mode, as before
    with pytest.raises(KeyboardInterrupt):
        api.synthesise(plant_c, calibration="targeted", encoding="compositional")
    assert seen[2] == TeamCalibrationSettings(mode="targeted", target_encoding="compositional")
    with pytest.raises(ValueError, match="mode must be one of"):
        api.synthesise(plant_c, calibration="some")


def test_targeted_on_map_c_calibrates_the_chosen_allocations_entries(plant_c, cache) -> None:
    folder = cache("map_c")
    settings = TeamCalibrationSettings(
        min_samples=8, first_samples=3, holdout_missions=6, batch_missions=1, round_batches=2,
        max_options=20, mode="targeted",
    )
    table, _ = derive_abstraction(plant_c, settings, workers=1, chooser=allocation_chooser)
    (raw,) = [f for f in (folder / "abstraction").glob("C_*.json")
              if ".table_" not in f.name and ".partial" not in f.name]
    samples = json.loads(raw.read_text())
    rec = table.provenance["targeted"]
    chosen = {rid: (r["type"], r["points"]) for rid, r in rec["allocation"].items()}
    assert sorted(p for _, pts in chosen.values() for p in pts) == list(plant_c.world.point_names)
    want_legs, want_dwell = allocation_entries(chosen.values())
    every_legs, every_dwell = team.entries(["runner"], list(plant_c.world.locations))
    assert len(want_legs | want_dwell) < len(every_legs | every_dwell)  # not every entry
    provisional = set(rec["provisional"]["legs"] + rec["provisional"]["dwell"])
    for key in every_legs | every_dwell:
        if key in want_legs | want_dwell:
            assert _tries(samples, key) >= 8, key
        else:  # provisional exactly where the traffic left an entry short
            assert (key in provisional) == (_tries(samples, key) < 8), key
            assert _tries(samples, key) >= 3, key
    require_calibrated(table, chosen.values(), "map C")


def test_the_targeted_samples_do_not_depend_on_the_worker_count(tmp_path, cache) -> None:
    plant = _plant(tmp_path)
    tables = []
    for name, workers in (("w1", 1), ("w2", 2)):
        folder = cache(name)
        table = derive_abstraction(plant, TARGETED, workers=workers, chooser=allocation_chooser)[0]
        tables.append((table, _samples(folder)))
    assert tables[0][0].to_json() == tables[1][0].to_json()
    assert tables[0][1] == tables[1][1]


def test_a_targeted_calibration_without_the_synthesis_choice_is_refused(tmp_path, cache) -> None:
    """The calibration is a layer below the synthesis: it is handed the choice, and one that
    is not handed it says what to pass before it drives anything."""
    cache("no_chooser")
    with pytest.raises(ValueError, match="pass chooser=amarl_sim.synthesis.targeted"):
        derive_abstraction(_plant(tmp_path), TARGETED, workers=1)


# -- a first pass of near legs (near_legs) ----------------------------------------------------


def test_the_first_pass_of_near_legs_is_the_dock_s_and_each_place_s_nearest(plant_c) -> None:
    model = model_figures(plant_c)
    names = list(plant_c.world.locations)
    every = team.entries(["runner"], names)[0]
    assert team.first_pass_legs(["runner"], names, model, 0) == every
    near = team.first_pass_legs(["runner"], names, model, 1)
    assert near < every
    for p in plant_c.world.point_names:  # every dock leg, both ways
        assert {team.leg_key("runner", DEPOT, p), team.leg_key("runner", p, DEPOT)} <= near
    for a in names:  # each place's nearest other place, both ways
        nearest = min((x for x in names if x != a),
                      key=lambda x: (model[team.leg_key("runner", a, x)]["length_m"], x))
        assert {team.leg_key("runner", a, nearest), team.leg_key("runner", nearest, a)} <= near
    # anything else only as the nearest of its other end
    for key in near - {team.leg_key("runner", a, b) for a in names for b in names
                       if DEPOT in (a, b) and a != b}:
        a, b = key.split(":")[1].split(">")
        firsts = {min((x for x in names if x != y),
                      key=lambda x, y=y: (model[team.leg_key("runner", y, x)]["length_m"], x))
                  for y in (a, b)}
        assert a in firsts or b in firsts, key


def test_a_leg_not_driven_is_priced_from_the_path_model_at_the_worst_driven_ratio() -> None:
    def stat(mean, n=10, ucb=True, failures=0):
        q = {"n": n, "mean": mean, "std": 0.1, "ucb": mean * 1.2 if ucb else None}
        return {"energy_pct": q, "risk": dict(q), "duration_s": dict(q),
                "success": {"n": n + failures, "failures": failures, "cut_short": 0,
                            "p": n / (n + failures) if n + failures else 0.0, "lcb": 0.5,
                            "reasons": []}}

    model = {k: {"energy_pct": 2.0, "risk": 0.01, "duration_s": 20.0} for k in
             ("runner:a>b", "runner:b>a", "runner:a>c", "runner:c>a", "runner:b>c")}
    stats = {"legs": {"runner:a>b": stat(3.0), "runner:b>a": stat(2.4),
                      "runner:a>c": stat(1.0, n=1, ucb=False),  # too few for a bound
                      "runner:c>a": stat(1.0, n=0, ucb=False, failures=3)},  # failed there
             "dwell": {}}
    priced, record = team.priced_statistics(stats, model, model)
    assert priced["legs"]["runner:a>b"] is stats["legs"]["runner:a>b"]  # measured: as it is
    assert priced["legs"]["runner:c>a"] is stats["legs"]["runner:c>a"]  # failed: as it is
    for key in ("runner:a>c", "runner:b>c"):  # none, or no bound: the model x 3.0 / 2.0
        e = priced["legs"][key]["energy_pct"]
        assert e["mean"] == pytest.approx(3.0) and e["ucb"] == e["mean"] and e["n"] == 0
        assert priced["legs"][key]["success"]["p"] == 1.0
    assert record["runner"]["legs"] == ["runner:a>c", "runner:b>c"]
    assert record["runner"]["ratios"]["energy_pct"] == pytest.approx(1.5)
    assert "runner:b>c" not in stats["legs"]  # the statistics given are not changed


NEAR = TeamCalibrationSettings(
    min_samples=8, first_samples=3, holdout_missions=6, batch_missions=1, round_batches=2,
    max_options=20, mode="targeted", near_legs=1,
)


def test_a_near_first_pass_calibrates_the_chosen_allocation_on_map_c(plant_c, cache) -> None:
    folder = cache("near")
    table, _ = derive_abstraction(plant_c, NEAR, workers=1, chooser=allocation_chooser)
    (raw,) = [f for f in (folder / "abstraction").glob("C_*.json")
              if ".table_" not in f.name and ".partial" not in f.name]
    samples = json.loads(raw.read_text())
    rec = table.provenance["targeted"]
    names = list(plant_c.world.locations)
    first = team.first_pass_legs(["runner"], names, model_figures(plant_c), 1)
    assert rec["near_legs"] == 1 and rec["first_pass_legs"] == len(first) < 20
    for key in first:  # the first pass drove its legs
        assert _tries(samples, key) >= 3, key
    for mission in samples["holdout"]:  # the held-out robots kept to the first pass's legs
        for robot in mission["robots"].values():
            for origin, target, *_ in robot["options"]:
                if origin != target:
                    assert team.leg_key(robot["type"], origin, target) in first
    chosen = {rid: (r["type"], r["points"]) for rid, r in rec["allocation"].items()}
    want_legs, want_dwell = allocation_entries(chosen.values())
    for key in want_legs | want_dwell:  # the allocation's entries all to the full samples
        assert _tries(samples, key) >= 8, key
    require_calibrated(table, chosen.values(), "map C")
    # A leg outside the first pass and the allocations chosen is in the table only as far as
    # the traffic drove it, and provisional unless it reached the full samples.
    provisional = set(rec["provisional"]["legs"])
    for key in team.entries(["runner"], names)[0] - first - want_legs:
        assert (key in provisional) == (_tries(samples, key) < 8), key


def test_near_legs_is_the_targeted_mode_s_and_part_of_its_key(plant_c) -> None:
    targeted = TeamCalibrationSettings(mode="targeted")
    near = dataclasses.replace(targeted, near_legs=3)
    assert "near_legs" not in targeted.record()  # the targeted mode's keys as before
    assert near.record()["near_legs"] == 3
    assert derive._cache_key(plant_c, near) != derive._cache_key(plant_c, targeted)
    with pytest.raises(ValueError, match="near_legs 3 needs mode 'targeted'"):
        TeamCalibrationSettings(near_legs=3)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="near_legs must be a whole number"):
            TeamCalibrationSettings(mode="targeted", near_legs=bad)


def test_synth_takes_near_legs_with_the_targeted_calibration_only(plant_c, monkeypatch) -> None:
    import amarl_sim.experiments.synth as synth_module
    from amarl_sim import api, cli

    seen = []

    def stub(plant, out, calibration=None, **_):
        seen.append(calibration)
        raise KeyboardInterrupt

    monkeypatch.setattr(synth_module, "synthesise_plant", stub)
    monkeypatch.setattr("amarl_sim.plant.load_plant", lambda *a, **k: plant_c)
    args = cli.build_parser().parse_args(["synth", "C", "--calibration", "targeted",
                                          "--near-legs", "4"])
    with pytest.raises(KeyboardInterrupt):
        cli.cmd_synth(args)
    assert seen[-1] == TeamCalibrationSettings(mode="targeted", near_legs=4)
    args = cli.build_parser().parse_args(["synth", "C", "--near-legs", "4"])
    with pytest.raises(ConfigError, match="--near-legs") as err:
        cli.cmd_synth(args)
    assert "--calibration targeted" in err.value.fix
    with pytest.raises(KeyboardInterrupt):
        api.synthesise(plant_c, calibration="targeted", near_legs=2)
    assert seen[-1] == TeamCalibrationSettings(mode="targeted", near_legs=2)
