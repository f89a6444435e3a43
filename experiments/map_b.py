"""Map B, the paper's Figure 8: Independent-Q on two Runners and a Scutum, as RL, as AMARL and as
AMARL with the runtime shield; the settings are in ``map_b.yaml``.

    python experiments/map_b.py            # the grid of map_b.yaml: 3 seeds x 200 episodes
    python experiments/map_b.py --quick    # a smoke run of the pipeline (see QUICK)

Writes ``risk.png`` (team risk per episode against the bound), ``battery.png`` (battery left
and its categories), ``summary.md`` and every run's ``episodes.csv`` under the settings' ``out``
folder, and prints the summary: per method, episodes to the first success, risk violations
over all episodes and the last 50, and success rate, team risk and battery left over the last
50, then the allocation AMARL is masked to. The paper's tables at episodes 50, 100, 150 and
200 are not printed: the report has no such tables; the figures show every episode, and each
run's ``episodes.csv`` holds the per-episode, per-robot records. Run again, it resumes a killed
grid. ``amarl reproduce --config experiments/map_b.yaml`` runs the same grid.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from amarl_sim.abstraction.derive import SoloCalibrationSettings
from amarl_sim.experiments.reproduce import load_config, run

SETTINGS = Path(__file__).with_suffix(".yaml")
#: What --quick changes: 1 seed x 2 episodes in one process, and AMARL's table from one solo
#: drive per option (its means; the full grid calibrates the team, minutes).
QUICK = {"seeds": 1, "episodes": 2, "workers": 1,
         "calibration": SoloCalibrationSettings(rollouts=1)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smoke run, not a result")
    ap.add_argument("--out", help="output folder (default: the settings' out; --quick: + _quick)")
    args = ap.parse_args(argv)
    cfg = load_config(SETTINGS)
    if args.quick:
        cfg = dataclasses.replace(cfg, **QUICK, out=cfg.out + "_quick")
    if args.out:
        cfg = dataclasses.replace(cfg, out=args.out)
    result = run(cfg)
    print((result.out / "summary.md").read_text())
    print("figures:", ", ".join(str(f) for f in result.figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
