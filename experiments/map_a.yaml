# The paper's Figures 6 and 7 (its Section 6): Map A, two Runners; Independent-Q and WoLF-PHC,
# the two best learners on Map C, each as RL, as AMARL and as AMARL with the runtime shield
# (beyond the paper). Read by experiments/map_a.py and by
# `amarl reproduce --config experiments/map_a.yaml` (flags given there replace these fields).
world: A
fleet: [runner, runner]
learners: [iql, wolf_phc]
methods: [rl, amarl, amarl-shield]
seeds: 5
episodes: 200
workers: 2
out: runs/map_a
