"""Map B, the paper's Figure 8: Independent-Q on two Runners and a Scutum, as RL, as AMARL and as
AMARL with the runtime shield; the settings are in ``map_b.yaml``.

    python experiments/map_b.py            # the grid of map_b.yaml: 5 seeds x 200 episodes
    python experiments/map_b.py --quick    # a smoke run of the pipeline (see QUICK)

Writes ``risk.png`` (team risk per episode against the bound), ``battery.png`` (battery left
and its categories), ``summary.md`` and every run's ``episodes.csv`` under the settings' ``out``
folder, and prints the summary: per method, episodes to the first success, risk violations
over all episodes and the last 50, and success rate, team risk and battery left over the last
50, then the allocation AMARL is masked to. The paper's tables at episodes 50, 100, 150 and
200 are in the report of the folder above the settings' ``out`` (``amarl report runs``).
Run again, it resumes a killed grid. ``amarl reproduce --config experiments/map_b.yaml`` runs the same grid.
"""

from __future__ import annotations

from pathlib import Path

from amarl_sim.abstraction.derive import SoloCalibrationSettings
from amarl_sim.experiments.reproduce import script_main

SETTINGS = Path(__file__).with_suffix(".yaml")
#: What --quick changes: 1 seed x 2 episodes in one process, and AMARL's table from one solo
#: drive per option (its means; the full grid calibrates the team, minutes).
QUICK = {"seeds": 1, "episodes": 2, "workers": 1,
         "calibration": SoloCalibrationSettings(rollouts=1)}


def main(argv: list[str] | None = None) -> int:
    """The grid of ``SETTINGS`` (``--quick``: with ``QUICK``; ``--out``: elsewhere)."""
    return script_main(SETTINGS, QUICK, argv)


if __name__ == "__main__":
    raise SystemExit(main())
