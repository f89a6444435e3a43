"""Stage three: synthesise safe abstract policies with Storm and turn one into an allocation.

``synthesise(table, encoding="allocation", select="min-risk")`` writes the abstract MDP
(``prism``; encodings ``allocation``: routes in table order, ``sortie``: the any-order bound,
``paper``: the paper's model), checks it with Storm (``storm``, the only module importing
stormpy), finds the energy-risk front of deterministic policies (``pareto``), picks a safe one
(``select``) and reads the per-robot allocation off its scheduler (``allocation``);
``write_outputs`` writes the run files. See docs/synthesis.md.
"""

from __future__ import annotations

from amarl_sim.synthesis.allocation import (
    Allocation,
    Infeasibility,
    InfeasibleError,
    Provenance,
    RobotAllocation,
)
from amarl_sim.synthesis.bounds import (
    RouteCharge,
    SortieCost,
    TriangleViolation,
    route_charges,
    route_of,
    sortie_cost,
    triangle_violations,
)
from amarl_sim.synthesis.compositional import COMPOSITIONAL
from amarl_sim.synthesis.outputs import OUTPUT_FILES, write_outputs
from amarl_sim.synthesis.pareto import FrontPoint, PolicyEvaluation, supported_front
from amarl_sim.synthesis.pipeline import synthesise
from amarl_sim.synthesis.prism import (
    ENCODINGS,
    Encoding,
    EncodingOptions,
    PrismModel,
    PropertySpec,
    mission_properties,
    write_model,
    write_properties,
)
from amarl_sim.synthesis.result import SynthesisResult
from amarl_sim.synthesis.select import SELECTION_RULES, SelectionRule, select


def synthesis_encodings() -> tuple[str, ...]:
    """The synthesis methods ``synthesise(encoding=...)`` takes, as ``amarl synth``, ``amarl
    train`` and ``amarl reproduce`` take them (``--encoding``, a settings file's ``encoding``):
    the PRISM encodings registered in ``prism.ENCODINGS`` now (a plugin may add one) and the
    compositional method."""
    return (*ENCODINGS, COMPOSITIONAL)


#: The method every command uses unless told otherwise (records made without the setting).
DEFAULT_ENCODING = "allocation"

__all__ = [
    "DEFAULT_ENCODING",
    "ENCODINGS",
    "OUTPUT_FILES",
    "SELECTION_RULES",
    "synthesis_encodings",
    "Allocation",
    "Encoding",
    "EncodingOptions",
    "FrontPoint",
    "Infeasibility",
    "InfeasibleError",
    "PolicyEvaluation",
    "PrismModel",
    "PropertySpec",
    "Provenance",
    "RobotAllocation",
    "RouteCharge",
    "SelectionRule",
    "SortieCost",
    "SynthesisResult",
    "TriangleViolation",
    "mission_properties",
    "route_charges",
    "route_of",
    "select",
    "sortie_cost",
    "supported_front",
    "synthesise",
    "triangle_violations",
    "write_model",
    "write_outputs",
    "write_properties",
]
