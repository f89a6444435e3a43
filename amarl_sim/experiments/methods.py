"""The three ways a learner is run: unconstrained (RL), masked to the verified allocation
(AMARL), and masked and shielded (AMARL with the runtime shield). A closed choice, parsed
straight from the CLI, YAML and run records; its title is how reports and figures name it."""

from __future__ import annotations

from enum import StrEnum


class Method(StrEnum):
    RL = "rl"  # unconstrained: every option allowed
    AMARL = "amarl"  # each robot masked to its verified allocation
    AMARL_SHIELD = "amarl-shield"  # and shielded: always able to finish within its risk budget

    @property
    def constrained(self) -> bool:
        """Masked to an allocation (and so needs one)."""
        return self is not Method.RL

    @property
    def shielded(self) -> bool:
        return self is Method.AMARL_SHIELD

    @property
    def title(self) -> str:
        """The method's name in reports and figures."""
        return _TITLES[self]


_TITLES = {Method.RL: "RL", Method.AMARL: "AMARL", Method.AMARL_SHIELD: "AMARL + shield"}

#: Every method, in the order reports list them.
METHODS: tuple[str, ...] = tuple(m.value for m in Method)


def method_title(method: str) -> str:
    """A method's title, or the name itself for one this package does not know."""
    return Method(method).title if method in METHODS else method
