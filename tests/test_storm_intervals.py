"""What stormpy 2.0's interval models do (docs/assurance.md, "Storm's interval models").

The abstraction's uncertainty is in costs, whose robust value is simply their upper bound: the
conservative table is an ordinary MDP. Interval transition probabilities would be the next
step (uncertain success probabilities); these tests pin down what works today, so that a change
in stormpy shows here.
"""

from __future__ import annotations

import pytest
import stormpy

INTERVAL_DRN = """// an interval MDP: action 0 reaches the goal with probability in [0.8, 0.95]
@type: MDP
@parameters

@reward_models

@nr_states
3
@nr_choices
4
@model
state 0 init
\taction 0
\t\t1 : [0.8, 0.95]
\t\t2 : [0.05, 0.2]
\taction 1
\t\t1 : [0.9, 0.9]
\t\t2 : [0.1, 0.1]
state 1 goal
\taction 0
\t\t1 : [1, 1]
state 2
\taction 0
\t\t2 : [1, 1]
"""


def test_prism_interval_updates_parse_but_do_not_build(tmp_path) -> None:
    path = tmp_path / "m.prism"
    path.write_text(
        "mdp\nmodule m\n  s : [0..2] init 0;\n"
        "  [a] s=0 -> [0.8,0.95]:(s'=1) + [0.05,0.2]:(s'=2);\n"
        "  [] s>0 -> true;\nendmodule\n"
    )
    prog = stormpy.parse_prism_program(str(path))
    with pytest.raises(RuntimeError, match="interval updates"):
        stormpy.build_model(prog, options=stormpy.BuilderOptions(build_full=True))


def test_an_interval_mdp_from_drn_is_checked_robustly(tmp_path) -> None:
    path = tmp_path / "m.drn"
    path.write_text(INTERVAL_DRN)
    model = stormpy.build_model_from_drn[stormpy.Interval](str(path))
    assert model.nr_states == 3
    prop = stormpy.parse_properties('Pmax=? [F "goal"]')[0]
    mode = stormpy.UncertaintyResolutionMode
    robust = stormpy.model_checking(model, prop, uncertainty_resolution_mode=mode.ROBUST,
                                    extract_scheduler=True)
    # The adversary gives action 0 its worst, 0.8: the robust optimum takes action 1 (0.9).
    assert robust.get_value(0) == pytest.approx(0.9)
    assert robust.get_scheduler().get_choice(0).get_deterministic_choice() == 1
    friendly = stormpy.model_checking(model, prop, uncertainty_resolution_mode=mode.COOPERATIVE)
    assert friendly.get_value(0) == pytest.approx(0.95)
    with pytest.raises(stormpy.exceptions.StormError, match="uncertainty resolution mode"):
        stormpy.model_checking(model, prop)
