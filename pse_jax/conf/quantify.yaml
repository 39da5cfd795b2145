# python -m pse_jax.quantify env=wildlife [levels=[0,3,6,9]] [num_samples=64] ...
defaults:
  - env: wildlife
  - _self_

levels: null         # noise levels to sweep; null: the env's own list
num_samples: 64      # (s, a, g) triples per level; states from random-policy rollouts
samples: 32          # next-state samples per side of each triple (K)
permutations: 200    # permutation-test resamples
gamma: 0.99          # discount in the Proposition-1 bound
seed: 0
out: null            # folder for table.json and breaking.png; default quantify/<env>-<date>-<time>
