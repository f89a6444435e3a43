"""The Storm adapter: the only module of amarl_sim that imports stormpy.

It builds a written PRISM model (float or exact arithmetic), checks properties, adds weighted
reward models for the front search, and evaluates a deterministic scheduler three ways: on the
Markov chain it induces (``model.apply_scheduler``), by propagating it through the MDP in plain
Python (an independent re-check that must agree), and, on small models, in exact arithmetic.
Facts about stormpy 2.0 this relies on are in ``docs/synthesis.md``.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import stormpy

from amarl_sim.synthesis.pareto import PolicyEvaluation
from amarl_sim.synthesis.prism import (
    LABEL_DONE,
    LABEL_END,
    LABEL_FAILED,
    TEAM_ENERGY,
    TEAM_RISK,
    PrismModel,
    energy_reward,
    risk_reward,
)

STORMPY_VERSION: str = stormpy.__version__

# Relative agreement required between Storm's induced-chain values and the Python re-check.
RECHECK_REL_TOL = 1e-9


class RecheckError(RuntimeError):
    """Two computations of a policy's value disagree: a bug, never a user error."""


@dataclass
class BuiltModel:
    """A PRISM model built by Storm.

    Args:
        prism: the written model.
        program: the parsed PRISM program.
        model: the sparse MDP.
        exact: built over rationals.
        build_s: seconds to parse and build.
    """

    prism: PrismModel
    program: Any
    model: Any
    exact: bool
    build_s: float
    # reward name -> (state-action, state) vectors: reading them out of Storm is slow
    rewards: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)

    @property
    def nr_states(self) -> int:
        return self.model.nr_states

    @property
    def nr_transitions(self) -> int:
        return self.model.nr_transitions

    @property
    def nr_choices(self) -> int:
        return self.model.nr_choices

    @property
    def initial_state(self) -> int:
        return self.model.initial_states[0]


def build(prism: PrismModel, *, exact: bool = False) -> BuiltModel:
    """Parse and build ``prism`` with state valuations and choice labels (``build_full``)."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.prism"
        path.write_text(prism.text)
        program = stormpy.parse_prism_program(str(path))
    value_type = stormpy.Rational if exact else float
    model = stormpy.build_model[value_type](
        program, options=stormpy.BuilderOptions(build_full=True)
    )
    return BuiltModel(prism, program, model, exact, time.perf_counter() - start)


def _property(built: BuiltModel, formula: str) -> Any:
    return stormpy.parse_properties(formula, built.program)[0]


def _properties(built: BuiltModel, formulas: list[str]) -> list[Any]:
    """``formulas`` parsed against ``built``'s program in one call: each call costs about what
    the program's size does (0.1 s at a 2 MB program), whatever it parses."""
    props = stormpy.parse_properties(";".join(formulas), built.program)
    if len(props) != len(formulas):
        raise RecheckError(f"{len(formulas)} formulas parsed as {len(props)} properties: "
                           f"{formulas}")
    return props


def _number(value: Any) -> float | Fraction:
    if isinstance(value, int | float):
        return value
    return Fraction(str(value))  # stormpy.Rational prints as "p/q"


def check(built: BuiltModel, formula: str) -> float | Fraction | bool | list[tuple[float, float]]:
    """Value of ``formula`` at the initial state.

    Returns a number for numerical queries (a Fraction on exact models), a bool for
    achievability (and infeasible constrained) queries, or the vertices of Storm's
    under-approximation of the Pareto front.
    """
    return _value_of(built, _property(built, formula))


def check_all(built: BuiltModel, formulas: list[str]) -> list[Any]:
    """:func:`check` of each of ``formulas``, their parsing done in one call."""
    return [_value_of(built, prop) for prop in _properties(built, formulas)]


def _value_of(built: BuiltModel, prop: Any) -> float | Fraction | bool | list[tuple[float, float]]:
    result = stormpy.model_checking(built.model, prop, only_initial_states=True)
    name = type(result).__name__
    if "Pareto" in name:
        vertices = result.get_under_approximation().vertices
        return sorted((float(v[0]), float(v[1])) for v in vertices)
    if "Qualitative" in name:
        return bool(result[built.initial_state])
    return _number(result.get_value(built.initial_state))


def solve(built: BuiltModel, formula: str) -> tuple[float | Fraction, Any]:
    """Optimum of a single-objective ``formula`` and a memoryless deterministic scheduler."""
    result = stormpy.model_checking(built.model, _property(built, formula), extract_scheduler=True)
    scheduler = result.get_scheduler()
    if not (scheduler.deterministic and scheduler.memoryless):
        raise RecheckError(f"Storm returned a randomised or memoryful scheduler for {formula}")
    return _number(result.get_value(built.initial_state)), scheduler


def add_weighted_reward(built: BuiltModel, name: str, weights: Mapping[str, float]) -> None:
    """Add reward model ``name`` = sum of ``weight * reward`` over named reward models.

    Names must parse in a property: ``w12`` does, ``w0.3`` does not.
    """
    vector = np.zeros(built.nr_choices)
    for reward, weight in weights.items():
        action, state = _rewards_of(built, reward)
        if state.any():
            raise RecheckError(f"reward model {reward} has state rewards; weights need action ones")
        vector += weight * action
    built.model.add_reward_model(
        name,
        stormpy.models.SparseRewardModel[float](
            optional_state_action_reward_vector=vector.tolist()
        ),
    )


def _rewards_of(built: BuiltModel, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(state-action rewards, state rewards) of a reward model, zeros for a missing part."""
    if name not in built.rewards:
        model = built.model
        rm = model.get_reward_model(name)
        action = rm.state_action_rewards if rm.has_state_action_rewards else []
        state = rm.state_rewards if rm.has_state_rewards else []
        built.rewards[name] = (
            np.asarray(action, dtype=float) if len(action) else np.zeros(model.nr_choices),
            np.asarray(state, dtype=float) if len(state) else np.zeros(model.nr_states),
        )
    return built.rewards[name]


def _labels_of_choice(model: Any, row: int) -> list[str]:
    return sorted(model.choice_labeling.get_labels_of_choice(row))


def _forward_values(built: BuiltModel, scheduler: Any, rewards: list[str]) -> dict[str, float]:
    """Expected rewards until "end" and P(done), by pushing probability through the MDP."""
    model = built.model
    end = model.labeling.get_states(LABEL_END)
    done = model.labeling.get_states(LABEL_DONE)
    starts = model.nondeterministic_choice_indices
    vectors = {r: _rewards_of(built, r) for r in rewards}
    totals = dict.fromkeys(rewards, 0.0)
    p_done = 0.0
    mass = {built.initial_state: 1.0}
    for _ in range(built.nr_states + 1):
        if not mass:
            break
        nxt: dict[int, float] = {}
        for state, p in mass.items():
            if end.get(state):
                p_done += p if done.get(state) else 0.0
                continue
            row = starts[state] + scheduler.get_choice(state).get_deterministic_choice()
            for r in rewards:
                totals[r] += p * float(vectors[r][0][row] + vectors[r][1][state])
            for entry in model.transition_matrix.get_row(row):
                nxt[entry.column] = nxt.get(entry.column, 0.0) + p * entry.value
        mass = nxt
    if mass:
        raise RecheckError('the policy\'s runs do not all reach "end"; it cannot be evaluated')
    totals["__p_done__"] = p_done
    return totals


def _success_path(
    built: BuiltModel, scheduler: Any, rewards: list[str]
) -> tuple[list[str], dict[str, float]]:
    """Choice labels and summed rewards of the run in which every leg succeeds."""
    model = built.model
    end = model.labeling.get_states(LABEL_END)
    failed = model.labeling.get_states(LABEL_FAILED)
    starts = model.nondeterministic_choice_indices
    vectors = {r: _rewards_of(built, r) for r in rewards}
    totals = dict.fromkeys(rewards, 0.0)
    labels: list[str] = []
    state = built.initial_state
    for _ in range(built.nr_states + 1):
        if end.get(state):
            return labels, totals
        row = starts[state] + scheduler.get_choice(state).get_deterministic_choice()
        labels += _labels_of_choice(model, row)
        for r in rewards:
            totals[r] += float(vectors[r][0][row] + vectors[r][1][state])
        onward = [
            e.column for e in model.transition_matrix.get_row(row) if not failed.get(e.column)
        ]
        if len(onward) != 1:
            raise RecheckError(f"choice {labels[-1:]} has {len(onward)} successors besides failure")
        state = onward[0]
    raise RecheckError('the policy\'s successful run never reaches "end"')


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= RECHECK_REL_TOL * max(1.0, abs(a), abs(b))


def evaluate_policy(built: BuiltModel, scheduler: Any) -> PolicyEvaluation:
    """Verified values of a deterministic scheduler.

    Expected values are model-checked on the induced Markov chain; the same values are then
    recomputed by forward propagation through the MDP, and any disagreement raises.

    Raises:
        RecheckError: the two computations disagree, or the policy does not always finish.
    """
    model = built.model
    robot_ids = built.prism.robot_ids
    rewards = [energy_reward(r) for r in robot_ids] + [risk_reward(r) for r in robot_ids]
    rewards += [TEAM_ENERGY, TEAM_RISK]
    chain = model.apply_scheduler(scheduler)
    init = chain.initial_states[0]

    props = _properties(built, [f'R{{"{r}"}}=? [F "{LABEL_END}"]' for r in rewards]
                        + [f'P=? [F "{LABEL_DONE}"]'])

    def on_chain(prop: Any) -> float:
        return float(stormpy.model_checking(chain, prop).get_value(init))

    expected = {r: on_chain(prop) for r, prop in zip(rewards, props, strict=False)}
    p_done = on_chain(props[-1])
    forward = _forward_values(built, scheduler, rewards)
    for name, value in [*expected.items(), ("__p_done__", p_done)]:
        if not _close(value, forward[name]):
            raise RecheckError(
                f"{name}: induced chain gives {value!r}, forward propagation {forward[name]!r}"
            )
    path, completed = _success_path(built, scheduler, rewards)
    return PolicyEvaluation(
        team_energy_pct=expected[TEAM_ENERGY],
        team_risk=expected[TEAM_RISK],
        p_done=p_done,
        energy_pct={r: expected[energy_reward(r)] for r in robot_ids},
        risk={r: expected[risk_reward(r)] for r in robot_ids},
        completed_energy_pct={r: completed[energy_reward(r)] for r in robot_ids},
        completed_risk={r: completed[risk_reward(r)] for r in robot_ids},
        path=tuple(path),
    )


def exact_policy_values(
    exact_built: BuiltModel, float_built: BuiltModel, scheduler: Any
) -> dict[str, Fraction]:
    """Expected rewards and P(done) of ``scheduler`` (found on the float model), exactly.

    Raises:
        RecheckError: the two builds do not have the same states in the same order.
    """
    a, b = exact_built.model, float_built.model
    if a.nr_states != b.nr_states or a.nr_choices != b.nr_choices:
        raise RecheckError(f"exact build has {a.nr_states} states, float build {b.nr_states}")
    for s in range(a.nr_states):
        if a.state_valuations.to_string(s) != b.state_valuations.to_string(s):
            raise RecheckError(f"state {s} differs between the exact and the float build")
    chain = a.apply_scheduler(scheduler.to_value_type(stormpy.Rational))
    init = chain.initial_states[0]
    robot_ids = exact_built.prism.robot_ids
    rewards = [energy_reward(r) for r in robot_ids] + [risk_reward(r) for r in robot_ids]
    rewards += [TEAM_ENERGY, TEAM_RISK]
    values: dict[str, Fraction] = {}
    for r in rewards:
        prop = stormpy.parse_properties(f'R{{"{r}"}}=? [F "{LABEL_END}"]', exact_built.program)[0]
        values[r] = Fraction(str(stormpy.model_checking(chain, prop).get_value(init)))
    prop = stormpy.parse_properties(f'P=? [F "{LABEL_DONE}"]', exact_built.program)[0]
    values["p_done"] = Fraction(str(stormpy.model_checking(chain, prop).get_value(init)))
    return values
