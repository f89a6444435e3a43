"""The top-level Python API's two verbs that wrap a pipeline stage: ``synthesise`` and ``train``.

``from amarl_sim import load_plant, PatrolEnv, rollout, synthesise, train`` is the whole API of
the README's "Use from Python"; the stages' own modules stay available for finer control
(``amarl_sim.synthesis.synthesise`` on an abstraction table, ``amarl_sim.experiments.train.run``
on a ``TrainConfig``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from amarl_sim.experiments.train import TrainConfig, TrainResult
    from amarl_sim.plant import Plant
    from amarl_sim.synthesis.result import SynthesisResult


def synthesise(
    plant: Plant,
    out: str | Path | None = None,
    *,
    select: str = "min-risk",
    encoding: str = "allocation",
    confidence: float = 0.95,
    noise: bool = True,
    progress: bool = True,
    calibration: str = "full",
    near_legs: int = 0,
) -> SynthesisResult:
    """Stages two and three on a plant: derive its abstraction (the team calibrated in the
    noisy plant, bounds at ``confidence``, cached), let Storm synthesise, select a safe policy
    and read off the per-robot allocation and its claim. What ``amarl synth`` does.

    Args:
        plant: from :func:`amarl_sim.load_plant`.
        out: a folder for the run files (PRISM model and properties, ``abstraction.json``,
            ``allocation.json``, the front); ``None`` writes nothing.
        select: a rule of ``synthesis.select.SELECTION_RULES``: ``min-risk`` (envelope-aware),
            ``paper-min-risk``, ``min-energy`` or ``balanced``.
        encoding: a method of ``synthesis.synthesis_encodings()``: a writer of
            ``synthesis.prism.ENCODINGS`` (``allocation``, ``sortie`` or ``paper``, small maps
            only) or ``compositional`` (each robot's share verified on its own model).
        confidence: the level of the table's bounds and of the claim.
        noise: calibrate in the noisy plant (the default) or the deterministic one.
        progress: a progress bar for the calibration and a line before and after Storm, on
            stderr.
        calibration: the team calibration's mode (``TeamCalibrationSettings.mode``):
            ``full`` (every leg and inspection to the full samples) or ``targeted`` (a first
            pass over all, then only the entries of the allocation it chooses, by this
            ``encoding`` and ``select``, to the full samples; the rest stay provisional and
            no claim rests on them). ``amarl synth --calibration targeted``.
        near_legs: the targeted calibration's first pass drives only the legs between each
            place and its ``near_legs`` nearest places, and the dock's; the others are priced
            from the path model and driven only if an allocation chosen uses them (0: every
            leg; ``TeamCalibrationSettings.near_legs``, ``amarl synth --near-legs``).

    Returns:
        The result: ``result.allocation`` (``None`` when no policy meets the map's limits:
        then ``result.infeasibility`` says why, with the best achievable values;
        ``result.require_allocation()`` raises ``InfeasibleError`` instead).
    """
    from amarl_sim.abstraction.derive import TeamCalibrationSettings
    from amarl_sim.experiments.synth import synthesise_plant

    if calibration == "targeted":
        settings = TeamCalibrationSettings(confidence=confidence, noise=noise, mode="targeted",
                                           target_encoding=encoding, target_select=select,
                                           near_legs=near_legs)
    else:
        settings = TeamCalibrationSettings(confidence=confidence, noise=noise, mode=calibration,
                                           near_legs=near_legs)
    return synthesise_plant(
        plant, out, select=select, encoding=encoding, calibration=settings, progress=progress
    )


def train(config: TrainConfig | None = None, /, **fields: Any) -> TrainResult:
    """Stage four: one resumable training run in the physics, as RL or AMARL.

    ``train(world="C", learner="iql", method="amarl", episodes=20, out="runs/c")`` or
    ``train(TrainConfig(...))``; fields given with a config replace the config's. AMARL without
    ``allocation_file`` synthesises one first (into ``<out>/synthesis``).

    Args:
        config: the run's settings.
        **fields: fields of :class:`~amarl_sim.experiments.train.TrainConfig` (``world``,
            ``fleet``, ``learner``: a name of ``learners.LEARNERS``, also one registered with
            ``learners.register_learner``; ``method``, ``episodes``, ``seed``, ``out``,
            ``encoding``: how AMARL's allocation is synthesised, ...).

    Returns:
        The run folder and its headline figures (``success_rate_last_50``,
        ``first_success``, ``risk_violations``).

    Raises:
        ConfigError: an unknown field or a bad value (it names the field).
        NoSafePolicyError: AMARL, and no policy meets the map's limits (a ConfigError of its
            own, ``amarl_sim.util.errors``; ``amarl train`` exits with 3 on it).
    """
    from dataclasses import fields as dataclass_fields

    from amarl_sim.experiments.train import TrainConfig, run
    from amarl_sim.util.errors import ConfigError

    known = {f.name for f in dataclass_fields(TrainConfig)}
    for name in fields:
        if name not in known:
            raise ConfigError("train", name, "unknown field",
                              f"use one of: {', '.join(sorted(known))}")
    cfg = replace(config, **fields) if config is not None else TrainConfig(**fields)
    return run(cfg)
