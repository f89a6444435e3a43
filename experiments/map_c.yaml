# The paper's Figures 4 and 5 (its Section 6): Map C, two Runners; Independent-Q, Team-Q and
# WoLF-PHC, each as RL, as AMARL and as AMARL with the runtime shield (beyond the paper).
# Read by experiments/map_c.py and by `amarl reproduce --config experiments/map_c.yaml`
# (flags given there replace these fields). Relative paths are from the folder you run in.
world: C
fleet: [runner, runner]
learners: [iql, team_q, wolf_phc]
methods: [rl, amarl, amarl-shield]
seeds: 5             # seeds 0..4 of every learner and method
episodes: 200        # per run
workers: 2           # parallel processes
out: runs/map_c
