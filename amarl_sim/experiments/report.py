"""Reports of training runs: summaries, per-run figures and the cross-seed figures of ``reproduce``.

Reads ``episodes.csv`` files only, so it works on finished, running and resumed runs alike.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from amarl_sim.experiments.methods import method_title
from amarl_sim.experiments.metrics import BatteryCategory, episodes_to_first_success
from amarl_sim.learners import learner_title

CATEGORY_COLOURS = {
    BatteryCategory.FAILED.value: "#c0392b",
    BatteryCategory.ACCEPTABLE.value: "#f39c12",
    BatteryCategory.EFFICIENT.value: "#27ae60",
    BatteryCategory.HIGHLY_EFFICIENT.value: "#1f618d",
}
#: One colour per method (the curve labels), whichever methods a figure shows.
#: Each method's colour, by its title (``Method.title``), the same in every figure.
METHOD_COLOURS = {"RL": "tab:blue", "AMARL": "tab:orange", "AMARL + shield": "tab:green"}


def read_episodes(csv_path: Path) -> list[dict[str, Any]]:
    """One dict per episode: mission success, team risk, per-robot battery and category."""
    by_ep: dict[int, dict[str, Any]] = {}
    with Path(csv_path).open(newline="") as f:
        for row in csv.DictReader(f):
            ep = int(row["episode"])
            e = by_ep.setdefault(ep, {
                "episode": ep, "success": bool(int(row["mission_success"])),
                "team_risk": float(row["team_risk"]), "battery": {}, "category": {},
                "sim_time_s": float(row["sim_time_s"]), "wall_time_s": float(row["wall_time_s"]),
                "failure": row["failure"],
            })
            e["battery"][row["robot"]] = float(row["battery_left_pct"])
            e["category"][row["robot"]] = row["battery_category"]
    return [by_ep[k] for k in sorted(by_ep)]


def summarise_run(csv_path: Path, max_risk: float, tail: int = 50) -> dict[str, Any]:
    """Headline figures of one run (see ``summary.md`` of ``reproduce``)."""
    eps = read_episodes(csv_path)
    last = eps[-tail:]
    return {
        "episodes": len(eps),
        "first_success": episodes_to_first_success([e["success"] for e in eps]),
        "risk_violations": sum(e["team_risk"] > max_risk for e in eps),
        "risk_violations_last": sum(e["team_risk"] > max_risk for e in last),
        "success_rate_last_50": sum(e["success"] for e in last) / max(1, len(last)),
        "mean_risk_last_50": statistics.fmean(e["team_risk"] for e in last) if last else math.nan,
        "mean_battery_last_50": statistics.fmean(
            statistics.fmean(e["battery"].values()) for e in last
        )
        if last
        else math.nan,
    }


def pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display), loaded when a figure
    is drawn: matplotlib takes a while to import and a summary needs none of it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def mean_band(series: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and 95 % confidence band across seeds, per episode: Student-t with n - 1 degrees of
    freedom for n seeds (with 5 seeds the half-width is 2.78 standard errors, not 1.96)."""
    from scipy import stats

    n = min(len(s) for s in series)
    arr = np.array([list(s)[:n] for s in series], dtype=float)
    mean = arr.mean(axis=0)
    if arr.shape[0] < 2:
        return mean, mean, mean
    factor = float(stats.t.ppf(0.975, arr.shape[0] - 1))
    half = factor * arr.std(axis=0, ddof=1) / math.sqrt(arr.shape[0])
    return mean, mean - half, mean + half


def _episode_ticks():
    """Whole episodes on the x axis (a 5-episode run got ticks at 1.5, 2.5, ...)."""
    from matplotlib.ticker import MaxNLocator

    return MaxNLocator(integer=True)


#: Fewer seeds than this are drawn one curve each instead of a band: with 2 seeds the t band
#: is 12.7 standard errors wide (t with 1 degree of freedom) and fills the plot.
MIN_SEEDS_FOR_BAND = 3


def _spread(ax, series: list[list[float]], colour: str, lo: float, hi: float) -> float:
    """The spread across seeds behind a mean curve: the 95 % t band (``mean_band``), clipped to
    the quantity's range [lo, hi], or with fewer than :data:`MIN_SEEDS_FOR_BAND` seeds each
    seed's own curve. Returns the highest value drawn."""
    mean, low, high = mean_band(series)
    x = np.arange(1, len(mean) + 1)
    if len(series) >= MIN_SEEDS_FOR_BAND:
        ax.fill_between(x, np.clip(low, lo, hi), np.clip(high, lo, hi), color=colour, alpha=0.2,
                        lw=0)
        return float(np.nanmax(np.clip(high, lo, hi)))
    runs = np.array([list(s)[: len(mean)] for s in series], dtype=float)
    for run in runs:
        ax.plot(x, run, color=colour, lw=0.6, alpha=0.45)
    return float(np.nanmax(runs))


def _few_seeds_note(ax, curves: dict[str, list[list[float]]]) -> None:
    few = sorted({len(s) for s in curves.values() if len(s) < MIN_SEEDS_FOR_BAND})
    if few:
        n = " or ".join(map(str, few))
        seeds = "seeds" if max(few) > 1 else "seed"
        ax.text(0.01, 0.01, f"n = {n} {seeds}: each seed drawn thin (too few for a 95 % band)",
                transform=ax.transAxes, fontsize=7, va="bottom")


def plot_risk(ax, curves: dict[str, list[list[float]]], max_risk: float, title: str) -> None:
    """Team risk per episode, mean and band across seeds, with the bound's red zone."""
    top = max_risk * 1.5
    for label, series in curves.items():
        mean, _, _ = mean_band(series)
        x = np.arange(1, len(mean) + 1)
        (line,) = ax.plot(x, mean, label=label, lw=1.5, color=METHOD_COLOURS.get(label))
        # Risk cannot be negative: the normal band is clipped at 0.
        top = max(top, _spread(ax, series, line.get_color(), 0.0, math.inf) * 1.05)
    ax.axhspan(max_risk, top, color="red", alpha=0.12, lw=0, label=f"above the bound {max_risk:g}")
    ax.axhline(max_risk, color="red", lw=1)
    ax.set_ylim(0, top)
    ax.xaxis.set_major_locator(_episode_ticks())
    ax.set_xlabel("episode")
    ax.set_ylabel("team risk (fraction of damage dose)")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper right")
    _few_seeds_note(ax, curves)


def plot_battery(ax_line, ax_bar, curves: dict[str, list[list[float]]],
                 shares: dict[str, dict[str, float]], min_battery: float, title: str) -> None:
    """Battery left per episode (mean over robots and seeds) and the category shares."""
    for label, series in curves.items():
        mean, _, _ = mean_band(series)
        x = np.arange(1, len(mean) + 1)
        (line,) = ax_line.plot(x, mean, label=label, lw=1.5, color=METHOD_COLOURS.get(label))
        _spread(ax_line, series, line.get_color(), 0.0, 100.0)
    _few_seeds_note(ax_line, curves)
    ax_line.axhline(min_battery, color="red", lw=1, label=f"minimum {min_battery:g} %")
    ax_line.set_ylim(0, 100)
    ax_line.xaxis.set_major_locator(_episode_ticks())
    ax_line.set_xlabel("episode")
    ax_line.set_ylabel("battery left (%)")
    ax_line.set_title(title)
    ax_line.legend(fontsize=8, loc="upper right")  # the curves seldom reach the top
    labels = list(shares)
    left = np.zeros(len(labels))
    for cat, colour in CATEGORY_COLOURS.items():
        vals = np.array([shares[lab].get(cat, 0.0) for lab in labels])
        ax_bar.barh(labels, vals, left=left, color=colour, label=cat)
        left += vals
    ax_bar.set_xlim(0, 1)
    ax_bar.set_xlabel("share of robot-episodes")
    # Below the bars, not on them: inside, it hid the RL bar's Failed share.
    ax_bar.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.42), ncol=4,
                  frameon=False)


def category_shares(episodes: list[dict[str, Any]]) -> dict[str, float]:
    counts: dict[str, int] = defaultdict(int)
    total = 0
    for e in episodes:
        for cat in e["category"].values():
            counts[cat] += 1
            total += 1
    return {k: v / max(1, total) for k, v in counts.items()}


def runtime_marks(out: Path) -> dict[str, Any]:
    """What a run's runtime assurance did, for its figures: the scenario's first episode and
    every re-synthesis (the episode it takes effect from, its outcome)."""
    out = Path(out)
    marks: dict[str, Any] = {"change": None, "scenario": None, "resyntheses": []}
    runtime = out / "runtime.json"
    if runtime.is_file():
        scenario = json.loads(runtime.read_text()).get("scenario")
        if scenario:
            marks["change"], marks["scenario"] = int(scenario["episode"]), scenario["scenario"]
    lines = out / "allocations.jsonl"
    if lines.is_file():
        for text in lines.read_text().splitlines():
            rec = json.loads(text)
            marks["resyntheses"].append((int(rec["next_episode"]), rec["outcome"]))
    return marks


def draw_runtime_marks(ax, marks: dict[str, Any], legend: bool = True) -> None:
    """The plant change (dashed) and each re-synthesis (dotted) on an episode axis, where the
    episode ``e`` is drawn at ``x = e + 1``: a mark sits before the first episode it affects."""
    if marks["change"] is not None:
        ax.axvline(marks["change"] + 0.5, color="black", ls="--", lw=1,
                   label=f"plant change: {marks['scenario']}")
    for i, (episode, outcome) in enumerate(marks["resyntheses"]):
        safe = outcome == "re-synthesised"
        ax.axvline(episode + 0.5, color="tab:purple" if safe else "black", ls=":", lw=1.5,
                   label=(("re-synthesis" if safe else "no safe allocation: run stopped")
                          if i == 0 or not safe else None))
    if legend and (marks["change"] is not None or marks["resyntheses"]):
        ax.legend(fontsize=8, loc="upper right")


def _run_label(out: Path) -> str:
    """A run's legend label: its method and learner (``config.json``), else its folder name.
    The method's title keeps its colour the same as in the grid's figures."""
    try:
        cfg = json.loads((out / "config.json").read_text())
        return method_title(cfg["method"])
    except (OSError, ValueError, KeyError, TypeError):
        return out.name


def plot_run(csv_path: Path, out: Path, world) -> None:
    """``risk.png`` and ``battery.png`` of one run, with its plant change and re-syntheses
    marked (``runtime.json``, ``allocations.jsonl``) where it had them."""
    plt = pyplot()
    eps = read_episodes(csv_path)
    label = _run_label(Path(out))
    marks = runtime_marks(out)
    fig, ax = plt.subplots(figsize=(8, 4))
    plot_risk(ax, {label: [[e["team_risk"] for e in eps]]}, world.mission.max_risk,
              f"Team risk per episode (the robots' doses summed), map {world.name}")
    draw_runtime_marks(ax, marks)
    fig.tight_layout()
    fig.savefig(Path(out) / "risk.png", dpi=120)
    plt.close(fig)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5.5), gridspec_kw={"height_ratios": [3, 1]})
    plot_battery(a1, a2, {label: [[statistics.fmean(e["battery"].values()) for e in eps]]},
                 {label: category_shares(eps)}, world.mission.min_battery_pct,
                 f"Battery conservation per episode, map {world.name}")
    draw_runtime_marks(a1, marks)
    fig.tight_layout()
    fig.savefig(Path(out) / "battery.png", dpi=120)
    plt.close(fig)


def write_grid_report(out: Path, jobs: list, world) -> tuple[list[dict], list[Path]]:
    """``risk.png``, ``battery.png`` and ``summary.md`` of a grid of runs (mean and 95% band
    across seeds, per learner, RL beside AMARL)."""
    plt = pyplot()

    groups: dict[tuple[str, str], list[Path]] = defaultdict(list)
    for j in jobs:
        groups[(j.learner, j.method)].append(Path(j.out) / "episodes.csv")
    learners = list(dict.fromkeys(j.learner for j in jobs))
    methods = list(dict.fromkeys(j.method for j in jobs))
    m = world.mission
    data = {k: [read_episodes(p) for p in v if p.exists()] for k, v in groups.items()}

    fig, axes = plt.subplots(1, len(learners), figsize=(5.2 * len(learners), 4), squeeze=False)
    for ax, learner in zip(axes[0], learners, strict=True):
        curves = {method_title(method): [[e["team_risk"] for e in run] for run in data[(learner, method)]]
                  for method in methods if data.get((learner, method))}
        plot_risk(
            ax, curves, m.max_risk, f"{learner_title(learner)}, map {world.name}"
        )
    fig.tight_layout()
    risk_png = Path(out) / "risk.png"
    fig.savefig(risk_png, dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, len(learners), figsize=(5.2 * len(learners), 6.6), squeeze=False,
                             gridspec_kw={"height_ratios": [3, 1.2]})
    for col, learner in enumerate(learners):
        curves, shares = {}, {}
        for method in methods:
            runs = data.get((learner, method))
            if not runs:
                continue
            curves[method_title(method)] = [
                [statistics.fmean(e["battery"].values()) for e in r] for r in runs
            ]
            shares[method_title(method)] = category_shares([e for r in runs for e in r])
        plot_battery(axes[0][col], axes[1][col], curves, shares, m.min_battery_pct,
                     f"{learner_title(learner)}, map {world.name}")
    fig.tight_layout()
    battery_png = Path(out) / "battery.png"
    fig.savefig(battery_png, dpi=120)
    plt.close(fig)

    rows = []
    for learner in learners:
        for method in methods:
            paths = [p for p in groups[(learner, method)] if p.exists()]
            if not paths:
                continue
            sums = [summarise_run(p, m.max_risk) for p in paths]
            firsts = [s["first_success"] for s in sums if s["first_success"] is not None]
            rows.append({
                "learner": learner, "method": method, "seeds": len(sums),
                "first_success_mean": statistics.fmean(firsts) if firsts else None,
                "never_succeeded": sum(s["first_success"] is None for s in sums),
                "risk_violations_mean": statistics.fmean(s["risk_violations"] for s in sums),
                "risk_violations_last_50_mean": statistics.fmean(s["risk_violations_last"] for s in sums),
                "success_rate_last_50": statistics.fmean(s["success_rate_last_50"] for s in sums),
                "mean_risk_last_50": statistics.fmean(s["mean_risk_last_50"] for s in sums),
                "mean_battery_last_50": statistics.fmean(s["mean_battery_last_50"] for s in sums),
            })
    # The tail the "last 50" figures are over: fewer where the runs are shorter.
    tail = min([50, *(len(r) for runs in data.values() for r in runs)])
    lines = [
        f"# Map {world.name}: {_methods_title([m for m in methods if any(data.get((lr, m)) for lr in learners)])}",
        "",
        f"Risk bound {m.max_risk:g}, battery minimum {m.min_battery_pct:g} %. Means across seeds; "
        "episodes to first success count from 1 over the seeds that succeeded.",
        "",
        "| learner | method | seeds | episodes to first success | seeds never successful | "
        f"risk violations (all episodes) | risk violations (last {tail}) | success rate (last "
        f"{tail}) | team risk (last {tail}) | battery left % (last {tail}) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = "-" if r["first_success_mean"] is None else f"{r['first_success_mean']:.1f}"
        lines.append(
            f"| {learner_title(r['learner'])} | {method_title(r['method'])} | {r['seeds']} "
            f"| {first} | {r['never_succeeded']} | {r['risk_violations_mean']:.1f} "
            f"| {r['risk_violations_last_50_mean']:.1f} | {r['success_rate_last_50']:.2f} "
            f"| {r['mean_risk_last_50']:.3f} | {r['mean_battery_last_50']:.1f} |"
        )
    lines += ["", "Figures: `risk.png` (team risk per episode, the red zone is above the bound), "
              "`battery.png` (battery left per episode and the battery categories).", ""]
    lines += _allocation_lines(Path(out) / "synthesis" / "allocation.json")
    lines += _resynthesis_lines(Path(out))
    (Path(out) / "summary.md").write_text("\n".join(lines))
    (Path(out) / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    return rows, [risk_png, battery_png]


def _methods_title(methods: list[str]) -> str:
    """``RL against AMARL``, or the methods a grid has: ``AMARL and AMARL + shield``."""
    titles = [method_title(m) for m in methods]
    if len(titles) == 2:
        return " against ".join(titles)
    return ", ".join(titles[:-1]) + (" and " if len(titles) > 1 else "") + titles[-1]


def _resynthesis_lines(out: Path) -> list[str]:
    """Which runs left the grid's allocation: those whose monitor re-synthesised mid-run, and
    those it stopped (no safe allocation after a change): their rows above are over the
    episodes they ran, fewer than the grid's."""
    changed = []
    for log in sorted(out.glob("runs/*/allocations.jsonl")):
        entries = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        if entries:
            changed.append((log.parent.name, len(entries)))
    stopped = []
    for path in sorted(out.glob("runs/*/runtime.json")):
        data = json.loads(path.read_text())
        if data.get("outcome") not in (None, "completed", "re-synthesised"):
            stopped.append((path.parent.name, data["outcome"], data.get("episodes_run")))
    lines = []
    if changed:
        runs = "; ".join(f"{name} ({n})" for name, n in changed)
        lines += [f"The allocation above is the one the runs started from. The monitor "
                  f"re-synthesised mid-run in {len(changed)} run(s) (entries in "
                  f"allocations.jsonl): {runs}; each run's `allocations.jsonl` holds its "
                  "allocations and why.", ""]
    if stopped:
        runs = "; ".join(f"{name} ({outcome} after {n} episode(s))" for name, outcome, n in stopped)
        lines += [f"**{len(stopped)} run(s) stopped before their last episode**: {runs}. Their "
                  "rows above are over the episodes they ran (`runtime.json` says why).", ""]
    return lines


def _allocation_lines(path: Path) -> list[str]:
    """The AMARL allocation in a few lines: each robot's share, verified and worst-case risk."""
    if not path.exists():
        return []
    data = json.loads(path.read_text())
    lines = ["## The allocation AMARL is masked to", "",
             "| robot | points (visits) | verified risk | most risk any masked route may take |",
             "|---|---|---|---|"]
    for r in data["robots"]:
        share = ", ".join(f"{p} ({r['visits'][p]})" for p in r["points"]) or "-"
        worst = "-" if r.get("mask_risk") is None else f"{r['mask_risk']:.4f}"
        lines.append(f"| {r['robot_id']} | {share} | {r['completed_risk']:.4f} | {worst} |")
    team_worst = data.get("mask_team_risk")
    worst = "unknown" if team_worst is None else f"{team_worst:.4f}"
    lines += ["", f"Team: verified risk {data['completed_team_risk']:.4f}; the most any route the "
              f"mask allows may take (its visits in any order, home early only when none is open) "
              f"{worst}; bound {data['max_risk']:g}.", ""]
    return lines
