"""Bad inputs as a new user writes them: each one a named error, before any work starts."""

from __future__ import annotations

import pickle

from amarl_sim.errors import ConfigError, NoSafePolicyError


def test_config_errors_cross_a_pickle_with_their_fields() -> None:
    for err in (ConfigError("w.yaml", "mission.max_risk", "out of range", "use <= 1"),
                NoSafePolicyError("w.yaml", "mission.max_risk", "no safe policy")):  # fmt: skip
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err)
        assert (back.source, back.field, back.problem, back.fix) == (
            err.source, err.field, err.problem, err.fix,
        )  # fmt: skip
        assert back.exit_code == err.exit_code
    assert NoSafePolicyError.exit_code == 3 and ConfigError.exit_code == 2
