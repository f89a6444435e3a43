"""The paper's grid as data (its Section 6, plus the shield): per map, its learners, its fleet
and the figures its results stand for; the seeds and episodes of every run. Read by
``amarl paper``, ``amarl reproduce`` and the input checks; it imports nothing of theirs."""

from __future__ import annotations

#: Learners of each map's experiment in the paper (Section 6).
PAPER_LEARNERS: dict[str, tuple[str, ...]] = {
    "C": ("iql", "team_q", "wolf_phc"),
    "A": ("iql", "wolf_phc"),
    "B": ("iql",),
}
#: Robot types of each map's experiment: two Runners, and on Map B a Scutum beside them.
PAPER_FLEETS: dict[str, str] = {
    "C": "runner,runner",
    "A": "runner,runner",
    "B": "runner,runner,scutum",
}
#: The paper's grid: per map, its learners and fleet.
PAPER_GRID = {m: (PAPER_LEARNERS[m], PAPER_FLEETS[m]) for m in PAPER_LEARNERS}
#: The paper's figures each map's results stand for.
PAPER_FIGURES = {"C": "Figures 4 and 5", "A": "Figures 6 and 7", "B": "Figure 8 and its tables"}
#: The paper's names of Map B's robots in its Figure 8 tables.
ROBOT_TITLES_B = {"robot_0": "Runner One", "robot_1": "Runner Two", "robot_2": "Scutum One"}
#: The paper's seeds and episodes per run (the grid ``amarl paper`` runs by default).
PAPER_SEEDS, PAPER_EPISODES = tuple(range(5)), 200
