"""The paper's experiments (its Section 6): each map's learners and fleet, and the learners' titles.

Plain data, shared by ``reproduce`` (a grid's defaults) and ``report`` (the figures' and the
summary's titles), so that neither has to import the other.
"""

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
#: The learners' names as the paper writes them.
LEARNER_TITLES: dict[str, str] = {
    "iql": "Independent-Q",
    "team_q": "Team-Q",
    "wolf_phc": "WoLF-PHC",
}
