seeds: 8
seed: 0
total_steps: 100000
log_every: 5
checkpoint_every: 60
out: runs/pse_modes/wildlife-d4-drift6-none
resume: null
progress: false
compile_cache: false
env:
  name: wildlife
  size: 7
  n_agents: 3
  max_steps: 100
  noise: 6
  slip: drift
  group: d4
alg:
  name: mappo
  num_envs: 16
  rollout_len: 100
  update_epochs: 4
  num_minibatches: 2
  lr: 0.0007
  anneal_lr: false
  gamma: 0.99
  gae_lambda: 0.95
  clip_eps: 0.2
  ent_coef: 0.01
  vf_coef: 1.0
  max_grad_norm: 10.0
  huber_delta: 10.0
  adam_eps: 1.0e-05
  hidden:
  - 64
  - 64
  activation: relu
  feature_norm: true
  value_norm: true
  recurrent: false
  gru_features: 64
  chunk_len: 10
pse:
  mode: none
  weight: 0.0
  weight_end: 0.0
  schedule: fixed
  value_weight: 0.0
