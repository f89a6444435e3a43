"""Writing a synthesis result to a run folder: PRISM, table, front (CSV and plot), allocation."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from amarl_sim.synthesis.result import SynthesisResult

OUTPUT_FILES = (
    "model.prism",
    "model.props",
    "abstraction.json",
    "pareto.csv",
    "pareto.png",
    "allocation.json",
)
"""Files ``write_outputs`` writes, in order."""


def _csv(result: SynthesisResult, path: Path) -> None:
    robots = result.table.robot_ids
    header = [
        "kind",
        "index",
        "reward_model",
        "weight_energy",
        "weight_risk",
        "team_energy_pct",
        "team_risk",
        "p_done",
        "risk_ok",
        "battery_ok",
        "safe",
        "selected",
    ]
    header += [f"completed_energy_pct_{r}" for r in robots] + [f"energy_pct_{r}" for r in robots]
    header += [f"risk_{r}" for r in robots]
    with path.open("w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(header)
        for p in result.front:
            ev = p.evaluation
            row = [
                "policy",
                p.index,
                p.reward_model,
                f"{p.weight_energy:.10g}",
                f"{p.weight_risk:.10g}",
                f"{ev.team_energy_pct:.10g}",
                f"{ev.team_risk:.10g}",
                f"{ev.p_done:.10g}",
                int(p.risk_ok),
                int(p.battery_ok),
                int(p.safe),
                int(result.selected is not None and p.index == result.selected.index),
            ]
            row += [f"{ev.completed_energy_pct[r]:.10g}" for r in robots]
            row += [f"{ev.energy_pct[r]:.10g}" for r in robots]
            row += [f"{ev.risk[r]:.10g}" for r in robots]
            out.writerow(row)
        sel = result.selected
        if sel is not None and all(p.index != sel.index for p in result.front):
            # Chosen off the front (envelope-aware selection), verified in its own model.
            ev = sel.evaluation
            row = ["selected_allocation", sel.index, sel.reward_model, f"{sel.weight_energy:.10g}",
                   f"{sel.weight_risk:.10g}", f"{ev.team_energy_pct:.10g}",
                   f"{ev.team_risk:.10g}", f"{ev.p_done:.10g}", int(sel.risk_ok),
                   int(sel.battery_ok), int(sel.safe), 1]
            row += [f"{ev.completed_energy_pct[r]:.10g}" for r in robots]
            row += [f"{ev.energy_pct[r]:.10g}" for r in robots]
            row += [f"{ev.risk[r]:.10g}" for r in robots]
            out.writerow(row)
        # Vertices of Storm's multi-objective Pareto front (randomised policies, no scheduler).
        for i, (e, r) in enumerate(result.checks.get("pareto", []) or []):
            out.writerow(
                ["storm_pareto_vertex", i, "", "", "", f"{e:.10g}", f"{r:.10g}"]
                + [""] * (len(header) - 7)
            )


def _plot(result: SynthesisResult, path: Path) -> None:
    # A bare Figure on the Agg canvas: no pyplot (its import is most of a second of `synth`).
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    table = result.table
    fig = Figure(figsize=(6.4, 4.6), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    front = list(result.front)
    if front:
        xs = [p.team_energy_pct for p in front]
        ys = [p.team_risk for p in front]
        ax.plot(xs, ys, "-", color="0.6", lw=1, zorder=1, label="deterministic front")
        safe = [p for p in front if p.safe]
        unsafe = [p for p in front if not p.safe]
        if safe:
            ax.scatter(
                [p.team_energy_pct for p in safe],
                [p.team_risk for p in safe],
                c="tab:green",
                s=30,
                zorder=5,  # over the star of the selected one, which is one of them
                label="safe policies",
            )
        if unsafe:
            ax.scatter(
                [p.team_energy_pct for p in unsafe],
                [p.team_risk for p in unsafe],
                c="tab:red",
                marker="x",
                s=30,
                zorder=3,
                label="outside the limits",
            )
    vertices = result.checks.get("pareto") or []
    if vertices:
        ax.plot(
            [v[0] for v in vertices],
            [v[1] for v in vertices],
            "--",
            color="tab:blue",
            lw=1,
            zorder=2,
            label="Storm Pareto front (randomised)",
        )
    ax.axhline(table.max_risk, color="tab:red", lw=1.2, label=f"risk bound {table.max_risk:g}")
    top = max([table.max_risk * 1.25] + [p.team_risk * 1.1 for p in front])
    bottom = min([0.0] + [p.team_risk for p in front])
    ax.axhspan(table.max_risk, top, color="tab:red", alpha=0.08)
    if result.selected is not None:
        s = result.selected
        ax.scatter(
            [s.team_energy_pct],
            [s.team_risk],
            marker="*",
            s=220,
            c="gold",
            edgecolors="black",
            zorder=4,
            label=f"selected ({result.rule})",
        )
    ax.set_ylim(bottom, top)
    ax.set_xlabel("expected team energy (% of one battery, summed over robots)")
    ax.set_ylabel("expected team risk (fraction of damage dose)")
    status = "feasible" if result.feasible else "INFEASIBLE"
    ax.set_title(
        f"{table.world}: energy-risk front ({result.encoding} encoding, {status})", fontsize=10
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path)


def write_outputs(result: SynthesisResult, out_dir: str | Path) -> dict[str, Path]:
    """Write ``OUTPUT_FILES`` into ``out_dir`` (created if missing); returns name -> path.

    ``allocation.json`` holds the allocation, or, when infeasible, ``{"feasible": false, ...}``
    with the reasons and the best achievable values.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in OUTPUT_FILES}
    paths["model.prism"].write_text(result.model.text)
    paths["model.props"].write_text(result.props_text)
    paths["abstraction.json"].write_text(result.table.to_json())
    _csv(result, paths["pareto.csv"])
    _plot(result, paths["pareto.png"])
    if result.allocation is not None:
        data = {"feasible": True, **result.allocation.to_dict()}
    else:
        info = result.infeasibility
        data = {
            "feasible": False,
            "world": result.table.world,
            "encoding": result.encoding,
            "reasons": list(info.reasons) if info else [],
            "best_risk": info.best_risk if info else None,
            "best_energy_pct": info.best_energy_pct if info else None,
            "best_min_battery_left_pct": info.best_min_battery_left_pct if info else None,
            "max_risk": result.table.max_risk,
            "min_battery_pct": result.table.min_battery_pct,
        }
    paths["allocation.json"].write_text(json.dumps(data, indent=2))
    for name, text in getattr(result, "extra_files", {}).items():  # compositional: per robot
        paths[name] = out / name
        paths[name].parent.mkdir(parents=True, exist_ok=True)
        paths[name].write_text(text)
    return paths
