# Predator-prey (envs/mpe.py): 3 learning predators chase a faster heuristic prey around 2 obstacles.
name: predator_prey
n_agents: 3
n_obstacles: 2
max_steps: 25
noise: 0            # intensity m: Gaussian noise of mean m and variance m on each coordinate
noise_mean: null
noise_var: null
group: d4           # d4 | c4 | c2 | trivial
actions: discrete   # discrete (5 moves) | continuous (a velocity in [-1, 1]^2)
