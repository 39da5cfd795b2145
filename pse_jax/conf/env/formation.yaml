# @package _global_
# Formation change (envs/formation.py): e-puck robots on a Perlin heightfield, MuJoCo MJX;
# needs the mjx extra: pip install -e ".[mjx]". Units: metres; a control step is 0.05 s.
env:
  name: formation
  n_agents: 4
  n_obstacles: 2
  max_steps: 200       # 10 s of simulated time
  noise: 0             # peak terrain height in centimetres (0 = flat)
  terrain_seed: null   # null: a new terrain every episode (symmetric in distribution); an int: one fixed map
  group: d4            # d4 | c4 | c2 | trivial
# MJX steps ~700 control steps/s on a 2-core CPU (README "Formation change"): a smaller default
# budget than the kinematic tasks' 200k; total_steps=... on the command line still wins.
total_steps: 48000
seeds: 2
