# Cooperative navigation (envs/mpe.py): N agents cover N landmarks in a walled 50x50 arena.
name: cooperative_navigation
n_agents: 3
n_landmarks: 3
max_steps: 25
noise: 0            # intensity m: Gaussian noise of mean m and variance m on each coordinate
noise_mean: null    # set apart from noise: a slope (non-zero mean) ...
noise_var: null     # ... or only roughness (zero mean, non-zero variance)
group: d4           # d4 | c4 | c2 | trivial
actions: discrete   # discrete (5 moves) | continuous (a velocity in [-1, 1]^2)
