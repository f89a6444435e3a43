"""Properties of the envelope, the envelope-aware selection and the hard shield, on random
small tables, against brute force (hypothesis)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from amarl_sim.abstraction.table import (
    DEPOT,
    AbstractionTable,
    DwellCost,
    MissingLegError,
    OptionCost,
)
from amarl_sim.synthesis.bounds import route_charges
from amarl_sim.synthesis.candidates import fitting_allocations
from amarl_sim.synthesis.envelope import RouteCosts, envelope
from amarl_sim.synthesis.shield import QUANTITIES, Shield

TYPES = ("runner", "scutum")


@st.composite
def tables(draw, max_points: int = 3, max_visits: int = 2, robots=None):
    """A random mission: 1-3 points, V 1-2, costs in [0, 10] % and [0, 0.05] risk, some
    point-to-point legs missing."""
    n = draw(st.integers(1, max_points))
    points = tuple(f"p{i + 1}" for i in range(n))
    visits = draw(st.integers(1, max_visits))
    robots = robots or draw(
        st.sampled_from(
            [(("robot_0", "runner"),), (("robot_0", "runner"), ("robot_1", "scutum")),
             (("robot_0", "runner"), ("robot_1", "runner"))]
        )
    )
    energy = st.floats(0.0, 10.0, allow_nan=False)
    risk = st.floats(0.0, 0.05, allow_nan=False)
    legs, dwell = {}, {}
    for rtype in {t for _, t in robots}:
        for a, b in itertools.permutations((DEPOT, *points), 2):
            if DEPOT not in (a, b) and draw(st.booleans()) and draw(st.booleans()):
                continue  # a missing move (a quarter of them)
            legs[(rtype, a, b)] = OptionCost(rtype, a, b, draw(energy), draw(risk), 10.0, 1.0)
        for p in points:
            dwell[(rtype, p)] = DwellCost(rtype, p, draw(energy), draw(risk), 4.0)
    bound = draw(st.floats(0.01, 0.4))
    minimum = draw(st.floats(0.0, 90.0))
    return AbstractionTable("rand", points, robots, visits, bound, minimum, legs, dwell)


def _cost(table, rtype, a, b, quantity):
    leg = table.legs.get((rtype, a, b))
    if leg is None:
        return None
    value = getattr(leg, quantity)
    if b != DEPOT:
        value += getattr(table.dwell[(rtype, b)], quantity)
    return value


def masked_routes(table, rtype, visits, shared=frozenset()):
    """Every route the AMARL mask allows: the visits in any order, no staying put, only moves
    the table has, depot to depot; back to the depot before the visits are done only where no
    point of the share is open (every one left is here, lacks the leg or is ``shared``: another
    robot may have reserved it)."""
    out = []

    def walk(loc, left, route, costs):
        if not any(left.values()):
            c = [_cost(table, rtype, loc, DEPOT, q) for q in QUANTITIES] if loc != DEPOT else [0, 0]
            if None not in c:
                out.append(
                    (
                        route + ((DEPOT,) if loc != DEPOT else ()),
                        [x + y for x, y in zip(costs, c, strict=True)],
                    )
                )
            return
        open_here = False
        for p, k in left.items():
            if k and p != loc:
                c = [_cost(table, rtype, loc, p, q) for q in QUANTITIES]
                if None not in c:
                    open_here = open_here or p not in shared
                    walk(
                        p,
                        {**left, p: k - 1},
                        route + (p,),
                        [x + y for x, y in zip(costs, c, strict=True)],
                    )
        if loc != DEPOT and not open_here:
            c = [_cost(table, rtype, loc, DEPOT, q) for q in QUANTITIES]
            walk(DEPOT, left, route + (DEPOT,), [x + y for x, y in zip(costs, c, strict=True)])

    walk(DEPOT, dict(visits), (DEPOT,), [0.0, 0.0])
    return out


def _lacks_a_move(table, rtype, points) -> bool:
    """Whether the table lacks a leg between two of ``points``: the mask offers every such move
    (it does not read the table), so no envelope bounds the share."""
    return any((rtype, a, b) not in table.legs for a in points for b in points if a != b)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables(robots=(("robot_0", "runner"),)), st.data())
def test_envelope_is_the_worst_masked_route(table, data):
    visits = {p: data.draw(st.integers(0, table.visits)) for p in table.points}
    shared = frozenset(p for p in table.points if data.draw(st.booleans()))
    if _lacks_a_move(table, "runner", [p for p, n in visits.items() if n]):
        with pytest.raises(MissingLegError):
            envelope(table, "robot_0", visits, shared=shared)
        return
    routes = masked_routes(table, "runner", visits, shared)
    env = envelope(table, "robot_0", visits, shared=shared)
    assert routes, "a route home through the depot always exists"
    worst_risk = max(c[0] for _, c in routes)
    worst_energy = max(c[1] for _, c in routes)
    assert abs(env.risk - worst_risk) <= 1e-12 + 1e-9 * worst_risk
    assert abs(env.energy_pct - worst_energy) <= 1e-12 + 1e-9 * worst_energy
    assert env.risk_route in {r for r, _ in routes}


def _fits(table, rtype, points):
    if not points:
        return 0.0, 0.0
    if _lacks_a_move(table, rtype, points):
        return math.inf, math.inf  # no envelope: never fits
    routes = masked_routes(table, rtype, dict.fromkeys(points, table.visits))
    return max(c[0] for _, c in routes), max(c[1] for _, c in routes)


def _canonical(table, assignment):
    """An assignment up to renaming robots of one type (the search's symmetry)."""
    by_robot = {}
    for p, rid in assignment.items():
        by_robot.setdefault(rid, []).append(p)
    types = dict(table.robots)
    return frozenset((types[rid], frozenset(pts)) for rid, pts in by_robot.items())


def _shrinking_table() -> AbstractionTable:
    """One Runner, p1 and p2 with two visits each: with p1 alone the mask sends it home between
    its visits (0.156 risk, over the 0.125 bound); with p2 too it may alternate, and every
    route's risk is at most 0.047. A second point shrinks the envelope: a search that prunes
    on the envelope of a partial share misses this allocation."""
    risk = {(DEPOT, "p1"): 0.03125, ("p1", DEPOT): 0.046875}
    legs = {("runner", a, b): OptionCost("runner", a, b, 0.0, risk.get((a, b), 0.0), 10.0, 1.0)
            for a, b in itertools.permutations((DEPOT, "p1", "p2"), 2)}
    dwell = {("runner", p): DwellCost("runner", p, 0.0, 0.0, 4.0) for p in ("p1", "p2")}
    return AbstractionTable("shrink", ("p1", "p2"), (("robot_0", "runner"),), 2, 0.125, 0.0,
                            legs, dwell)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables())
@example(_shrinking_table())
def test_fitting_allocations_are_exactly_those_whose_masks_fit(table):
    robots = list(table.robots)
    budget = table.battery_budget_pct
    brute = set()
    for owners in itertools.product(range(len(robots)), repeat=len(table.points)):
        assignment = {p: robots[i][0] for p, i in zip(table.points, owners, strict=True)}
        sets = {rid: [p for p, o in assignment.items() if o == rid] for rid, _ in robots}
        if any(route_charges(table, t, sets[rid]) is None for rid, t in robots):
            continue  # its verified route (table order) needs a move the table lacks
        envs = {rid: _fits(table, t, sets[rid]) for rid, t in robots}
        if sum(e[0] for e in envs.values()) <= table.max_risk + 1e-9 and all(
            e[1] <= budget + 1e-9 for e in envs.values()
        ):
            brute.add(_canonical(table, assignment))
    search = fitting_allocations(table)
    assert search.exhaustive
    found = {_canonical(table, c.assignment) for c in search.candidates}
    assert found == brute
    types = dict(table.robots)
    for c in search.candidates:  # each with its envelopes' exact values
        for rid, pts in c.points.items():
            risk, energy = _fits(table, types[rid], list(pts))
            assert abs(c.envelope_risk[rid] - risk) <= 1e-12 + 1e-9 * risk
            assert abs(c.envelope_energy_pct[rid] - energy) <= 1e-12 + 1e-9 * energy
    ranks = [(c.team_risk, c.team_energy_pct) for c in search.candidates]
    assert ranks == sorted(ranks)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables())
@example(_shrinking_table())
def test_the_bounded_envelope_of_large_shares_stays_sound(table):
    """With the exact search off (every share bounded, as shares too large for it are), every
    allocation found fits on the exact envelopes too, and each bound is at least the worst
    masked route: selection can only become more cautious."""
    exact = {_canonical(table, c.assignment) for c in fitting_allocations(table).candidates}
    bounded = fitting_allocations(table, max_exact_states=0)
    assert {_canonical(table, c.assignment) for c in bounded.candidates} <= exact
    types = dict(table.robots)
    for c in bounded.candidates:
        for rid, pts in c.points.items():
            risk, energy = _fits(table, types[rid], list(pts))
            assert c.envelope_risk[rid] >= risk - 1e-12 and c.envelope_energy_pct[rid] >= energy - 1e-12


def _fits_with_reserve(table, route, budgets) -> bool:
    spent = [0.0, 0.0]
    for a, b in zip(route, route[1:], strict=False):
        spent = [
            x + _cost(table, "runner", a, b, q) for x, q in zip(spent, QUANTITIES, strict=True)
        ]
        home = (
            [0.0, 0.0] if b == DEPOT else [_cost(table, "runner", b, DEPOT, q) for q in QUANTITIES]
        )
        if any(x + h > budgets[q] + 1e-12 for x, h, q in zip(spent, home, QUANTITIES, strict=True)):
            return False
    return True


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables(robots=(("robot_0", "runner"),)), st.data())
def test_the_shield_is_sound(table, data):
    quota = {p: data.draw(st.integers(1, table.visits)) for p in table.points}
    probe = Shield(table, {"robot_0": quota}, {"robot_0": 1e9}, {"robot_0": 1e9})
    least = {q: probe.finish("robot_0", DEPOT, quota, q) for q in QUANTITIES}
    slack = data.draw(st.floats(0.0, 0.5))
    budgets = {
        q: least[q] * (1 + slack) + data.draw(st.floats(0.0, 1.0)) * 1e-3 for q in QUANTITIES
    }
    shield = Shield(table, {"robot_0": quota}, {"robot_0": budgets["risk"]},
                    {"robot_0": budgets["energy_pct"]})
    seen = 0

    def explore(loc, left, spent, depth):
        nonlocal seen
        seen += 1
        assert depth < 40
        for q in QUANTITIES:  # every state a shielded route reaches keeps its budgets
            assert spent[q] <= budgets[q] + 1e-9
        decision = shield.decide("robot_0", loc, left, spent, [DEPOT, *table.points])
        assert not decision.forced  # the way home always fits
        # Some option always: home, or (home withheld as giving up) an admissible point.
        assert DEPOT in decision.allowed or decision.allowed - {DEPOT}
        if loc == DEPOT and not any(left.values()):
            return
        if decision.stuck:
            return  # retired in the dock: its spending stops here, within budget
        for t in decision.allowed:
            if t == loc or (t != DEPOT and left.get(t, 0) == 0):
                continue
            bound = shield.option_bound("robot_0", loc, t)
            # The plant costs at most the bounds (the claim's event): here exactly the bounds.
            nxt = {q: spent[q] + bound[q] for q in QUANTITIES}
            new_left = dict(left)
            if t != DEPOT:
                new_left[t] -= 1
            explore(t, new_left, nxt, depth + 1)

    # At the start the robot can begin its share whenever some masked route fits its budgets
    # with the way home reserved at every point it reaches.
    start = shield.decide("robot_0", DEPOT, quota, dict.fromkeys(QUANTITIES, 0.0),
                          [DEPOT, *table.points])
    if any(
        _fits_with_reserve(table, route, budgets)
        for route, _ in masked_routes(table, "runner", quota)
    ):
        assert not start.stuck
    explore(DEPOT, dict(quota), dict.fromkeys(QUANTITIES, 0.0), 0)
    assert seen > 1 or start.stuck


def _recursive_best(table, rtype, points, quantity, pick, shared):
    """The route programme as a plain memoised recursion over the reachable states (how it was
    written before it was solved in numpy): the reference for values and routes."""
    pts = tuple(sorted(points))
    places = (DEPOT, *pts)
    leg = {(a, b): getattr(table.legs[(rtype, a, b)], quantity)
           for a in places for b in places if a != b and (rtype, a, b) in table.legs}
    dwell = {p: getattr(table.dwell[(rtype, p)], quantity) for p in pts}
    memo = {}

    def best(loc, left):
        if (loc, left) in memo:
            return memo[(loc, left)]
        if not any(left):
            out = (leg[(loc, DEPOT)], (DEPOT,)) if loc != DEPOT else (0.0, ())
        else:
            options, stay_out = [], False
            for i, p in enumerate(pts):
                if left[i] and p != loc and (loc, p) in leg:
                    stay_out = stay_out or p not in shared
                    cost, route = best(p, left[:i] + (left[i] - 1,) + left[i + 1 :])
                    options.append((leg[(loc, p)] + dwell[p] + cost, (p, *route)))
            if loc != DEPOT and not stay_out:
                cost, route = best(DEPOT, left)
                options.append((leg[(loc, DEPOT)] + cost, (DEPOT, *route)))
            out = pick(options)
        memo[(loc, left)] = out
        return out

    return best


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables(max_points=4, max_visits=3, robots=(("robot_0", "runner"),)), st.data())
def test_the_numpy_route_programme_is_the_recursion_bit_for_bit(table, data):
    """Every state's value (exactly, not within a tolerance) and route, for max and min, with
    shared points: the published envelopes cannot move by a rounding."""
    quota = {p: data.draw(st.integers(0, table.visits)) for p in table.points}
    shared = frozenset(p for p in table.points if data.draw(st.booleans()))
    if data.draw(st.booleans()):  # ties: make every leg cost the same
        table = dataclasses.replace(
            table, legs={key: OptionCost(*key, 1.0, 0.01, 10.0, 1.0) for key in table.legs}
        )
    for quantity, pick in itertools.product(QUANTITIES, (max, min)):
        costs = RouteCosts(table, "robot_0", quota, quantity, pick, shared=shared)
        reference = _recursive_best(table, "runner", quota, quantity, pick, shared)
        assert costs.exact
        for left in itertools.product(*(range(quota[p] + 1) for p in costs.points)):
            for loc in (DEPOT, *costs.points):
                assert costs.best(loc, left) == reference(loc, left)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables(max_points=4, max_visits=3, robots=(("robot_0", "runner"),)), st.data())
def test_route_bounds_of_large_shares_bracket_the_exact_values(table, data):
    """Above the exact programme's size the worst route is bounded from above and the cheapest
    from below, from every state."""
    quota = {p: data.draw(st.integers(0, table.visits)) for p in table.points}
    shared = frozenset(p for p in table.points if data.draw(st.booleans()))
    for quantity, pick in itertools.product(QUANTITIES, (max, min)):
        exact = RouteCosts(table, "robot_0", quota, quantity, pick, shared=shared)
        bounded = RouteCosts(table, "robot_0", quota, quantity, pick, shared=shared, max_states=0)
        assert not bounded.exact
        for left in itertools.product(*(range(quota[p] + 1) for p in exact.points)):
            for loc in (DEPOT, *exact.points):
                value, route = bounded.best(loc, left)
                assert route == ()
                if pick is max:
                    assert value >= exact.best(loc, left)[0] - 1e-12
                else:
                    assert value <= exact.best(loc, left)[0] + 1e-12


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tables(max_points=6, max_visits=3), st.integers(1, 3))
def test_branch_and_bound_keeps_the_best_allocations_of_the_full_search(table, keep):
    """The best ``keep`` of the full search, in its order, whatever the bound prunes."""
    table = dataclasses.replace(table, max_risk=1.0, min_battery_pct=0.0)  # many fit
    full = fitting_allocations(table)
    best = fitting_allocations(table, keep=keep)
    assert best.exhaustive and best.candidates == full.candidates[:keep]
    assert len(full.candidates) == full.fitting >= best.fitting >= len(best.candidates)
    assert best.nodes <= full.nodes
