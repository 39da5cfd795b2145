# python -m pse_jax.train env=wildlife alg=mappo pse=pse seeds=4 total_steps=2e5 ...
defaults:
  - _self_             # first, so that an env may set its own default budget (formation does)
  - env: wildlife
  - alg: mappo
  - pse: pse

seeds: 4               # trained together as a vmap axis in one compiled call
seed: 0                # base seed; seed i uses PRNGKey(seed) split into `seeds` keys
total_steps: 200000    # env steps per seed (rounded up to whole chunks of log_every updates)
log_every: 5           # updates per compiled chunk: one progress bar / CSV tick each
checkpoint_every: 60   # seconds between checkpoints (also at the end and on Ctrl-C)
out: null              # run folder; default runs/<env>-<alg>-<pse>-<date>-<time>
resume: null           # a run folder to continue (its saved config is used; total_steps may grow)
progress: true         # show a progress bar
compile_cache: false   # persistent XLA cache in ~/.cache/pse_jax (faster second start)
