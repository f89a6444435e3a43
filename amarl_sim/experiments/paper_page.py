"""The paper's results page (Markdown): one section per map, from the figures and claims of
:mod:`amarl_sim.experiments.claims`, and each map's two figures (``risk.png``,
``battery.png``).

:func:`render` gives the whole page of a folder of records; it is both ``report.md`` and the
published ``docs/results.md``, so ``amarl report --check`` compares its lines with the page.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from amarl_sim.experiments.claims import COMPLIANT_SHARE, TAIL, claims, map_figures
from amarl_sim.experiments.methods import METHODS, method_title
from amarl_sim.experiments.paper_grid import (
    PAPER_EPISODES,
    PAPER_FIGURES,
    PAPER_GRID,
    PAPER_LEARNERS,
    PAPER_SEEDS,
    ROBOT_TITLES_B,
)
from amarl_sim.experiments.records import map_folders
from amarl_sim.experiments.report import plot_battery, plot_risk, pyplot
from amarl_sim.learners import learner_title
from amarl_sim.util.errors import ConfigError

#: Each map's figures, as :func:`plot_map` names them in the map's folder.
FIGURES = {"risk": "risk.png", "battery": "battery.png"}


def _fmt_t(t: Mapping[str, float], digits: int = 2, lo: float = -math.inf,
           hi: float = math.inf) -> str:
    """A mean and its t interval, the interval clipped to the quantity's range [lo, hi] (a
    rate's mean lies in [0, 1] whatever the t interval around it says)."""
    if not t["n"] or math.isnan(t["mean"]):
        return "-"
    if t["n"] < 2:
        return f"{t['mean']:.{digits}f}"
    return (f"{t['mean']:.{digits}f} [{max(lo, t['lo']):.{digits}f}, "
            f"{min(hi, t['hi']):.{digits}f}]")


def _fmt_cp(c: Mapping[str, float]) -> str:
    """A count over episodes, its rate and its Clopper-Pearson interval, in %."""
    return f"{c['k']} / {c['n']} ({100 * c['rate']:.1f} %, CP [{100 * c['lo']:.1f}, {100 * c['hi']:.1f}] %)"


def map_section(name: str, fig: Mapping[str, Any], figures: Mapping[str, str]) -> list[str]:
    """The markdown of one map: allocation, figures, summary table, claims, tables."""
    alloc = fig["allocation"]
    lines = [f"## Map {name}" + (f" (the paper's {PAPER_FIGURES[name]})" if name in PAPER_FIGURES
                                  else ""), ""]
    lines += [f"Risk bound {fig['bound']:g}, battery minimum {fig['minimum']:g} %.", ""]
    if alloc is None:
        lines += ["No AMARL run in this folder, so no allocation: the bound and the minimum are "
                  "the world's mission.", ""]
    else:
        lines += _allocation_lines(alloc)
    lines += _results_lines(name, fig, figures)
    return lines + [""]


def _allocation_lines(alloc: Mapping[str, Any]) -> list[str]:
    claim = alloc.get("claim", {}).get("sentence")
    lines = ["The allocation AMARL was masked to (`allocation.json`):", "",
              "| robot | type | points | verified battery left % | verified risk | "
              "most risk of a masked route | most energy % of a masked route |",
              "|---|---|---|---|---|---|---|"]
    for r in alloc["robots"]:
        lines.append(
            f"| {r['robot_id']} | {r['robot_type']} | {', '.join(r['points']) or '-'} | "
            f"{r['battery_left_pct']:.1f} | {r['completed_risk']:.4f} | "
            f"{'-' if r.get('mask_risk') is None else format(r['mask_risk'], '.4f')} | "
            f"{'-' if r.get('mask_energy_pct') is None else format(r['mask_energy_pct'], '.1f')} |"
        )
    shield = "the mask alone does not keep every limit (the shield is required)" if alloc.get(
        "requires_shield") else "the mask alone keeps every limit"
    return lines + ["", f"Team: verified risk {alloc['completed_team_risk']:.4f}; {shield}. "
                    f"Claim: {claim or '-'}", ""]


def _results_lines(name: str, fig: Mapping[str, Any], figures: Mapping[str, str]) -> list[str]:
    rows, lines = fig["rows"], []
    # The tail the "last 50" figures are over: fewer where the runs are shorter.
    tail = min([TAIL, *(n for r in rows.values() for n in r["episodes_per_run"])])
    for key, path in figures.items():
        lines += [f"![{key}]({path})", ""]
    lines += ["Means across seeds with Student-t 95 % intervals (n = seeds); rates over "
              "episodes with Clopper-Pearson 95 % intervals.", "",
              "An episode *meets every requirement* when the mission is done, the team's risk "
              "is within the bound and every robot ends at or above the battery minimum.", "",
              "| learner | method | seeds x episodes | episodes to first success | "
              "episodes to first meeting every requirement | "
              f"team risk over the bound, all episodes | highest team risk | success, last {tail} | "
              f"every requirement met, last {tail} | "
              f"team risk, last {tail} | battery left %, last {tail} | outcomes |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (learner, method), r in rows.items():
        outcomes = ", ".join(f"{k} {v}" for k, v in r["outcomes"].items())
        never = f" ({r['never_successful']} never)" if r["never_successful"] else ""
        never_ok = f" ({r['never_compliant']} never)" if r["never_compliant"] else ""
        n_eps = r["episodes"] // max(1, r["seeds"])
        lines.append(
            f"| {learner_title(learner)} | {method_title(method)} | "
            f"{r['seeds']} x {n_eps} | {_fmt_t(r['first_success'], 1, 1, n_eps)}{never} | "
            f"{_fmt_t(r['first_compliant'], 1, 1, n_eps)}{never_ok} | "
            f"{_fmt_cp(r['risk_over'])} | {r['highest_team_risk']:.4f} | "
            f"{_fmt_t(r['success_last'], 2, 0, 1)} | {_fmt_t(r['compliant_last'], 2, 0, 1)} | "
            f"{_fmt_t(r['team_risk_last'], 4, 0)} | {_fmt_t(r['battery_last'], 1, 0, 100)} | "
            f"{outcomes} |"
        )
    lines += ["", "The paper's claims:", ""]
    for c in claims(fig):
        detail = ""
        if "amarl_over" in c:
            rl = ", ".join(f"{100 * x:.1f} %" for x in c["rl_rates"])
            def over(k: int | None) -> str:
                return "-" if k is None else str(k)

            detail = (f"AMARL episodes over the bound: {over(c['amarl_over'])}; with the "
                      f"shield: {over(c['shield_over'])}; RL's share over it: {rl or '-'}")
        elif "shares" in c:
            detail = (f"share of the last {tail} episodes meeting every requirement, mean over "
                      f"seeds, at least {100 * COMPLIANT_SHARE:.0f} % needed: ") + ("; ".join(
                f"{method_title(m)} " + ", ".join(f"{100 * x:.0f} %" for x in v)
                for m, v in c["shares"].items() if v) or "-")
        elif "never" in c:
            def when(x: float, never: int) -> str:
                if math.isnan(x):
                    return "never"
                return f"{x:.1f}" + (f" ({never} seeds never)" if never else "")

            detail = "first episode meeting every requirement, mean over seeds: " + ("; ".join(
                f"{learner_title(lr)} AMARL {when(a, na)} against RL {when(r, nr)}"
                for lr, (a, r), (na, nr) in zip(c["learners"], c["pairs"], c["never"], strict=True))
                or "-")
        else:
            detail = f"battery left %, last {tail} episodes: " + ("; ".join(
                f"{learner_title(lr)} AMARL {a:.1f} against RL {r:.1f}"
                for lr, (a, r) in zip(c["learners"], c["pairs"], strict=True)) or "-")
        lines.append(f"- **{c['claim']}**: {c['verdict']} ({detail}).")
    tables = [(k, r["tables"]) for k, r in rows.items() if r["tables"]]
    if name == "B" and tables:
        lines += ["", "The paper's Map B tables: the team risk of episode N (mean across seeds, "
                  "t interval) and, per robot, the battery categories of episodes N-49..N "
                  "(share of robot-episodes):", ""]
        for (learner, method), t in tables:
            lines += [f"{learner_title(learner)}, {method_title(method)}:", "",
                      "| episode | team risk | " + " | ".join(
                          f"{ROBOT_TITLES_B.get(rid, rid)}: Failed / Acceptable / Efficient / Highly Efficient"
                          for rid in sorted(next(iter(t.values()))["categories"])) + " |",
                      "|---|---|" + "---|" * len(next(iter(t.values()))["categories"])]
            for n, row in t.items():
                cells = [
                    " / ".join(f"{100 * row['categories'][rid].get(cat, 0.0):.0f}"
                               for cat in ("Failed", "Acceptable", "Efficient", "Highly Efficient"))
                    for rid in sorted(row["categories"])
                ]
                lines.append(f"| {n} | {_fmt_t(row['team_risk'], 4, 0)} | " + " | ".join(cells) + " |")
            lines.append("")
    return lines


def plot_map(name: str, fig: Mapping[str, Any], out: Path) -> dict[str, str]:
    """``risk.png`` and ``battery.png`` of one map (mean and t band across seeds)."""
    plt = pyplot()
    rows = fig["rows"]
    learners = list(dict.fromkeys(lr for lr, _ in rows))
    out.mkdir(parents=True, exist_ok=True)
    f, axes = plt.subplots(1, len(learners), figsize=(5.2 * len(learners), 4), squeeze=False)
    for ax, learner in zip(axes[0], learners, strict=True):
        curves = {method_title(m): rows[(learner, m)]["curves"]["risk"] for m in METHODS
                  if (learner, m) in rows}
        plot_risk(ax, curves, fig["bound"], f"{learner_title(learner)}, map {name}")
    f.tight_layout()
    f.savefig(out / FIGURES["risk"], dpi=110)
    plt.close(f)
    f, axes = plt.subplots(2, len(learners), figsize=(5.2 * len(learners), 6.6), squeeze=False,
                           gridspec_kw={"height_ratios": [3, 1.2]})
    for col, learner in enumerate(learners):
        curves = {method_title(m): rows[(learner, m)]["curves"]["battery"] for m in METHODS
                  if (learner, m) in rows}
        shares = {method_title(m): rows[(learner, m)]["shares"] for m in METHODS if (learner, m) in rows}
        plot_battery(axes[0][col], axes[1][col], curves, shares, fig["minimum"],
                     f"{learner_title(learner)}, map {name}")
    f.tight_layout()
    f.savefig(out / FIGURES["battery"], dpi=110)
    plt.close(f)
    return dict(FIGURES)


def render(source: Path, figure_prefix: str = "",
           figs: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """The whole report (Markdown) of a folder holding ``map_<x>/`` records: a paper run's
    (``runs/paper``) or published ones (``docs/results``).

    Args:
        source: the folder.
        figure_prefix: put before each figure's ``map_<x>/<name>.png`` (the published page
            sits beside its folder: ``results/``).
        figs: each map's :func:`~amarl_sim.experiments.claims.map_figures`, where the caller
            has them already (they are computed from the records otherwise).
    """
    maps = map_folders(source)
    if figs is None:
        figs = {name: map_figures(folder) for name, folder in maps}
    lines = [
        "# Results: the paper's experiments on the noisy plant",
        "",
        "Generated by `amarl report` from the per-episode records beside it (`episodes.csv.gz`) "
        "and the allocations the AMARL runs were masked to (`allocation.json`); "
        "`amarl report <folder> --check <folder>` (the folder of these records, e.g. "
        "`docs/results`) recomputes every number below from those files and fails on a "
        "difference. What the guarantee is and how it is measured: "
        "[assurance.md](assurance.md).",
        "",
        _grid_sentence(figs),
        "",
        *_provenance_lines(source),
        "```",
        "amarl paper --seeds 5 --workers 2 --out runs/paper",
        "amarl report runs/paper --publish docs/results      # this page and its records",
        "amarl report docs/results --check docs/results      # every number recomputed",
        "```",
        "",
    ]
    for name, folder in maps:
        figures = {k: f"{figure_prefix}{folder.name}/{v}" for k, v in FIGURES.items()}
        lines += map_section(name, figs[name], figures)
    return "\n".join(lines).rstrip("\n") + "\n"


#: Beside a folder's map records: the plant model and code its records come from (written by
#: ``benchmarks/publish_all.py``; a folder without it says nothing of them).
PROVENANCE_FILE = "provenance.json"


def _provenance_lines(source: Path) -> list[str]:
    """The sentence naming the plant model and commit of the records, from ``provenance.json``
    in ``source`` (none where the file is absent, as in folders published before it)."""
    path = Path(source) / PROVENANCE_FILE
    if not path.is_file():
        return []
    try:
        p = json.loads(path.read_text())
        commits = "commits" if " " in str(p["commit"]) else "commit"
        line = (f"The records come from plant model {int(p['plant_model'])}, made at {commits} "
                f"{p['commit']} (code version {p['code_version']} of the sources they depend on"
                f"; `benchmarks/publish_all.py`).")
    except (ValueError, KeyError, TypeError) as exc:
        raise ConfigError(str(path), "plant_model, commit, code_version",
                          f"unreadable: {type(exc).__name__}: {exc}",
                          "write it again (benchmarks/publish_all.py), or remove it") from exc
    return [line, ""]


def _grid_sentence(figs: Mapping[str, Mapping[str, Any]]) -> str:
    """What grid the records hold: the paper's (in its words), or what this folder has."""
    grid = {name: {lr: sorted((m for (lr2, m) in fig["rows"] if lr2 == lr), key=METHODS.index)
                   for lr, _ in fig["rows"]} for name, fig in figs.items()}
    runs = [r for fig in figs.values() for r in fig["rows"].values()]
    paper = (
        list(grid) == list(PAPER_GRID)
        and all(list(grid[m]) == list(PAPER_LEARNERS[m]) for m in grid)
        and all(ms == list(METHODS) for m in grid for ms in grid[m].values())
        and all(tuple(r["seed_ids"]) == PAPER_SEEDS and r["episodes_per_run"] == [PAPER_EPISODES]
                for r in runs)
    )
    if paper:
        return (
            "The grid is the paper's Section 6 with the shield beside it: Map C with "
            "Independent-Q, Team-Q and WoLF-PHC, Map A with Independent-Q and WoLF-PHC, Map B "
            "with Independent-Q (two Runners, and a Scutum on Map B); each as RL (every option "
            "allowed), AMARL (each robot masked to its share of the verified allocation) and "
            "AMARL with the runtime shield; seeds 0-4, 200 episodes each, learning included "
            "(every episode counts, exploration too), in the noisy plant, AMARL's table from the "
            "team calibration. To make it again and check it:"
        )

    def seeds(ids: Sequence[int]) -> str:
        return (f"seed {ids[0]}" if len(ids) == 1 else f"seeds {ids[0]}-{ids[-1]}"
                if list(ids) == list(range(ids[0], ids[-1] + 1)) else
                "seeds " + ", ".join(map(str, ids)))

    parts = []
    for name, learners in grid.items():
        rows = figs[name]["rows"]
        ids = sorted({i for r in rows.values() for i in r["seed_ids"]})
        eps = sorted({n for r in rows.values() for n in r["episodes_per_run"]})
        who = "; ".join(f"{learner_title(lr)} as " + ", ".join(method_title(m) for m in ms)
                        for lr, ms in learners.items())
        parts.append(f"Map {name}: {who} ({seeds(ids)}, "
                     f"{' or '.join(map(str, eps))} episodes each)")
    return (
        "This folder holds a smaller grid than the paper's (Section 6: Maps C, A and B, each of "
        "their learners as RL, AMARL and AMARL with the shield, seeds 0-4, 200 episodes each), "
        "so the figures and verdicts below are of these runs only: " + "; ".join(parts) + ". "
        "The paper's grid, made and checked:"
    )

