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

from pathlib import Path

from amarl_sim.abstraction.derive import SoloCalibrationSettings
from amarl_sim.experiments.reproduce import script_main

SETTINGS = Path(__file__).with_suffix(".yaml")
#: What --quick changes: 1 seed x 2 episodes of Independent-Q in one process, and AMARL's table
#: from one solo drive per option (its means; the full grid calibrates the team, minutes).
QUICK = {"seeds": 1, "episodes": 2, "learners": ("iql",), "workers": 1,
         "calibration": SoloCalibrationSettings(rollouts=1)}


def main(argv: list[str] | None = None) -> int:
    """The grid of ``SETTINGS`` (``--quick``: with ``QUICK``; ``--out``: elsewhere)."""
    return script_main(SETTINGS, QUICK, argv)


if __name__ == "__main__":
    raise SystemExit(main())
