# Wildlife monitoring (envs/wildlife.py): toroidal grid, drones catch a poacher.
name: wildlife
size: 7            # odd, >= 3
n_agents: 3
max_steps: 100
noise: 0           # slip level 0..9: each move slips with probability noise/10
slip: drift        # drift (fixed direction: breaks symmetry) | uniform (symmetric in distribution)
group: c4          # trivial | c2 | c4 | d4
