# The paper's Figure 8 and its tables (its Section 6): Map B, two Runners and a Scutum;
# Independent-Q as RL, as AMARL and as AMARL with the runtime shield (beyond the paper).
# Read by experiments/map_b.py and by `amarl reproduce --config experiments/map_b.yaml`
# (flags given there replace these fields). 5 seeds, as in docs/results.md.
world: B
fleet: [runner, runner, scutum]
learners: [iql]
methods: [rl, amarl, amarl-shield]
seeds: 5
episodes: 200
workers: 2
out: runs/map_b
