"""``amarl synth``: derive the abstraction of a plant, synthesise and write a verified allocation."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from amarl_sim.abstraction.derive import CalibrationSettings, agreement_summary, derive_abstraction


def synthesise_plant(plant, out: str | Path | None, select: str = "min-risk",
                     encoding: str = "allocation", calibration: CalibrationSettings | None = None,
                     progress: bool = False, workers: int | None = None,
                     battery_resolution_pct: float = 0.1):
    """Derive the table, synthesise, write the outputs into ``out`` (``None``: nowhere);
    returns the result.

    The allocation carries its claim (:func:`claim_of`): what is guaranteed, at which
    confidence, under which assumptions. Battery counters count in units of
    ``battery_resolution_pct`` (each charge rounded up: 0.1 % units lose at most a tenth of a
    point per charge; the table's bounds already hold the margin). With ``progress``, a bar
    while the abstraction is
    calibrated in the physics (a cache hit skips it) and a line on stderr before and after
    Storm's synthesis. The synthesis of a table, method and rule made before comes from the
    cache (:mod:`amarl_sim.synthesis.cache`).
    """
    import dataclasses

    from amarl_sim.abstraction.team import require_calibrated
    from amarl_sim.experiments.checks import check_synthesis_folder
    from amarl_sim.synthesis import write_outputs
    from amarl_sim.synthesis.cache import synthesise_cached
    from amarl_sim.synthesis.targeted import allocation_chooser

    if out is not None:  # before the calibration: what the folder holds is not written over
        check_synthesis_folder(Path(out), plant.world, plant.fleet)
    table, report = derive_abstraction(plant, calibration, progress=progress, workers=workers,
                                       chooser=allocation_chooser)
    name = plant.world.name
    if progress:
        print(f"synthesising map {name}'s allocation with Storm ({encoding}, {select}) ...",
              file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    # Storm in a child process: a signal stops it at once; a model too large is refused
    # first. The same table, method and rule synthesised before: its result, from the cache.
    result, cached = synthesise_cached(table, encoding=encoding, select=select,
                                       battery_resolution_pct=battery_resolution_pct)
    if progress:
        verdict = "a safe allocation" if result.feasible else "no safe policy"
        source = "from the cache" if cached else f"{time.perf_counter() - t0:.1f} s"
        print(f"synthesised map {name}: {verdict}, {result.states} states, {source}",
              file=sys.stderr, flush=True)
    if result.allocation is not None:
        # A targeted calibration's table: the synthesis on it is the one its last pass made,
        # whose entries it topped up, so this holds by construction, unless the synthesis
        # here is not that one (another encoding or rule than the calibration's).
        require_calibrated(
            table, ((r.robot_type, r.points) for r in result.allocation.robots),
            f"map {name}'s synthesis ({encoding}, {select})",
        )
        allocation = dataclasses.replace(
            result.allocation, claim=claim_of(result.allocation, report)
        )
        result = dataclasses.replace(result, allocation=allocation)
    if out is None:
        return result
    out = Path(out)
    write_outputs(result, out)
    # abstraction.json: the option table and, beside it, its statistics, the held-out check and
    # how the path model agrees with the physics.
    abstraction = json.loads((out / "abstraction.json").read_text())
    abstraction["calibration"] = {"agreement": agreement_summary(report), **report}
    (out / "abstraction.json").write_text(json.dumps(abstraction, indent=1) + "\n")
    return result


def joint_bounds(c: float, types: set[str], robots: int) -> tuple[int, int, float, float]:
    """What a claim's statements, each at ``c``, give all at once by a union bound: the number
    of factors (the team's risk, one energy factor per robot type), of statements (the team's
    risk, each robot's battery), the confidence that every factor holds and the probability
    that an episode keeps every limit."""
    factors, statements = 1 + len(types), 1 + robots
    return (factors, statements, round(max(0.0, 1.0 - factors * (1.0 - c)), 9),
            round(max(0.0, 1.0 - statements * (1.0 - c)), 9))


#: How a claim's energy factors sample the held-out missions (``team.mission_factor``): one ratio
#: per mission and robot type, so each order-statistic bound counts exchangeable missions only.
#: Claims without this field pooled one ratio per robot-mission (plant model 6 and before).
ENERGY_FACTOR_SAMPLES = "one ratio per held-out mission and robot type (the worst of its robots)"


def claim_of(allocation, report: dict) -> dict:
    """What the allocation guarantees in the plant, in one sentence and its parts.

    Team calibration: Storm verified the allocation on the table (team-calibrated means times
    the mission factors, whose held-out missions give each statement's probability and
    confidence); the mask envelope says whether AMARL alone keeps every limit or only with the
    shield.
    """
    bound, minimum = allocation.max_risk, allocation.min_battery_pct
    if report.get("method") != "team":
        return {
            "sentence": "No confidence statement: the table holds single-robot means "
            "(solo calibration); the verified values are expectations of one robot alone in "
            "the plant.",
            "confidence": None,
            "holds_for": [],
        }
    prov, factors = report["provenance"], report["mission_factors"]
    c = prov["confidence"]
    methods = ["amarl-shield"] if allocation.requires_shield else ["amarl", "amarl-shield"]
    who = "AMARL with the shield" if allocation.requires_shield else "AMARL (with or without the shield)"
    robots = [r for r in allocation.robots if r.points]
    n_factors, n_statements, joint_confidence, joint_probability = joint_bounds(
        c, {r.robot_type for r in robots}, len(robots)
    )
    sentence = (
        f"With {c:.0%} confidence for each statement on its own, each episode of {who} keeps "
        f"the team's risk at or under {bound:g} with probability at least {c:.0%}, and each "
        f"robot ends it at or above {minimum:g} % battery with probability at least {c:.0%}, "
        "provided none of its legs fails and the plant's disturbances and traffic are those of "
        f"the team calibration ({prov['coverage_missions']} + {prov['holdout_missions']} "
        f"missions). All of it at once (a union bound over its {n_factors} factors and "
        f"{n_statements} statements): with {joint_confidence:.0%} confidence, every limit in an "
        f"episode with probability at least {joint_probability:.0%}."
    )
    worst_env = allocation.mask_team_risk
    energy = ", ".join(f"{t} x{f['rho']:.3f} (from {f['bound']['n']} missions, the worst of "
                       f"its robots in each)" for t, f in factors["energy"].items())
    risk = factors["risk"]
    reasons = [
        f"Storm verified the allocation's routes on the table: team risk "
        f"{allocation.completed_team_risk:.4g} <= {bound:g}, least battery left "
        f"{min(r.battery_left_pct for r in allocation.robots if r.points):.3g} % >= {minimum:g} %.",
        (
            f"Every route the AMARL mask allows fits too (team risk at most {worst_env:.4g}, "
            "every robot's battery within its budget)."
            if not allocation.requires_shield
            else "The AMARL mask allows routes beyond a limit (team risk up to "
            + (f"{worst_env:.4g}" if worst_env is not None else "unknown")
            + ", or a battery below the minimum); the shield admits only options after which "
            "the robot's table values still fit its budgets, so it keeps every limit where the "
            "mask alone does not."
        ),
        f"The table's energy and risk are the team-calibrated means (at least "
        f"{prov['min_samples']} samples per leg and inspection{_targeted_note(prov)}, the fleet "
        "in the plant at once) "
        f"times mission factors: energy {energy}; risk x{risk['rho']:.3f} (from "
        f"{risk['bound']['n']} missions). Each factor is a distribution-free {c:.0%}-confidence "
        f"upper bound on the {c:.0%} quantile of held-out missions' measured cost over the sum "
        "of their options' means (an order statistic; the scenario approach).",
    ]
    return {
        "sentence": sentence,
        "confidence": c,
        "per_episode_probability_at_least": c,
        "holds_for": methods,
        "why": reasons,
        "assumptions": [
            "Option costs in use are drawn as in the team calibration: the same plant, noise "
            "models and seed-independent statistics (stationary, no change to the plant).",
            "The team meets traffic like that of the calibration missions; the mission-level "
            "event was checked on exploring-team routes, not on every policy.",
            "A leg that fails (stall, time limit) is outside the claim; its rate is the "
            "table's success probability.",
            "Learners act through the AMARL mask as PatrolEnv gives it by default "
            "(invalid_action='raise'): with 'noop', a robot may stand still outside the dock, "
            "a wait the table does not price.",
        ],
        "joint": {"confidence_at_least": joint_confidence,
                  "per_episode_probability_at_least": joint_probability,
                  "factors": n_factors, "statements": n_statements},
        # What the order statistics count: exchangeable missions, not a mission's robots.
        "energy_factor_samples": ENERGY_FACTOR_SAMPLES,
        "delta_split": (
            f"delta = {1 - c:.2g} for each statement: the risk statement rests on one factor "
            "(the team's risk), each robot's battery statement on its type's energy factor, "
            f"each an order-statistic bound at confidence {c:g}; the per-option bounds beside "
            "the table's values (the monitor's) are separate statements about one option."
        ),
    }


def _targeted_note(prov: dict) -> str:
    """For a targeted calibration's table: which of its entries the claim rests on."""
    rec = prov.get("targeted")
    if not rec:
        return ""
    n = len(rec["provisional"]["legs"]) + len(rec["provisional"]["dwell"])
    return (f" that the allocation and its AMARL mask can use; the table's {n} other entries "
            f"are provisional, from the first pass's {rec['first_samples']} samples, and "
            "price no route of the allocation")


def validate_allocation(plant, allocation, runs: int, out: str | Path | None = None) -> dict:
    """Run the allocation's routes ``runs`` times in the noisy plant, all robots at once, and
    compare measured team risk and per-robot battery with the verified values."""
    from amarl_sim.abstraction.confidence import t_interval
    from amarl_sim.sim.mission import run_routes

    routes = {r.robot_id: [t for t in r.route[1:]] for r in allocation.robots if r.points}
    reports = [run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=1_000 + k,
                          noise=True) for k in range(runs)]

    def interval(values: list[float], predicted: float) -> dict:
        mean, lo, hi = t_interval(values, 0.95)  # Student-t over the runs
        return {"mean": mean, "ci95": [lo, hi], "predicted": predicted, "n": len(values),
                "max": max(values), "values": values}

    result = {
        "runs": runs,
        "success_rate": sum(r["success"] for r in reports) / runs,
        "team_risk": interval([r["team_risk"] for r in reports], allocation.completed_team_risk),
        "robots": {
            ra.robot_id: {
                "battery_left_pct": interval(
                    [r["robots"][ra.robot_id]["battery_left_pct"] for r in reports],
                    ra.battery_left_pct,
                ),
                "risk": interval(
                    [r["robots"][ra.robot_id]["risk"] for r in reports], ra.completed_risk
                ),
            }
            for ra in allocation.robots
        },
    }
    if out is not None:
        (Path(out) / "validation.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
