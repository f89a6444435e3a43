# Map E, beyond the paper: the facility-scale plant (24 points, 14 rooms), four Runners and two
# Scutums; Independent-Q and WoLF-PHC as RL, as AMARL and as AMARL with the runtime shield.
# Read by `amarl reproduce --config experiments/map_e.yaml` (flags given there replace these
# fields). Its allocation needs the compositional synthesis (the default encoding of 6 robots x
# 24 points is refused before it starts, docs/scale.md). Cold, planning and calibration take
# about 50 minutes on 2 busy cores (docs/scale.md, Map E); the allocation verified on that
# table needs the shield to keep every battery (AMARL without it is the mask alone). The
# claim's benchmark on it: benchmarks/assurance.py --maps E (benchmarks/results/assurance_e.md).
world: E
fleet: [runner, runner, runner, runner, scutum, scutum]
learners: [iql, wolf_phc]
methods: [rl, amarl, amarl-shield]
encoding: compositional
# The targeted team calibration, its first pass on the legs between each place and its three
# nearest (docs/scale.md, "A first pass of near legs"): the claim rests on the entries the chosen
# allocation uses, each to the full samples.
calibration: targeted
near_legs: 3
seeds: 5
episodes: 200
workers: 2
out: runs/map_e
