"""Map C, the paper's Figures 4 and 5: Independent-Q, Team-Q and WoLF-PHC on two Runners, each
as RL, as AMARL and as AMARL with the runtime shield; the settings are in ``map_c.yaml``.

    python experiments/map_c.py            # the grid of map_c.yaml: 5 seeds x 200 episodes
    python experiments/map_c.py --quick    # a smoke run of the pipeline (see QUICK)

Writes ``risk.png`` (Figure 4: team risk per episode against the bound), ``battery.png``
(Figure 5: battery left and its categories), ``summary.md`` and every run's ``episodes.csv``
under the settings' ``out`` folder, and prints the summary. Run again, it resumes a killed
grid. ``amarl reproduce --config experiments/map_c.yaml`` runs the same grid.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from amarl_sim.abstraction.derive import SoloCalibrationSettings
from amarl_sim.experiments.reproduce import load_config, run

SETTINGS = Path(__file__).with_suffix(".yaml")
#: What --quick changes: 1 seed x 2 episodes of Independent-Q in one process, and AMARL's table
#: from one solo drive per option (its means; the full grid calibrates the team, minutes).
QUICK = {"seeds": 1, "episodes": 2, "learners": ("iql",), "workers": 1,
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
