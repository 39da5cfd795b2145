# MAPPO (train/mappo.py); defaults from supplement Table 1 where it gives them.
name: mappo
num_envs: 16
rollout_len: 100
update_epochs: 4
num_minibatches: 2
lr: 7.0e-4
anneal_lr: false
gamma: 0.99
gae_lambda: 0.95
clip_eps: 0.2
ent_coef: 0.01
vf_coef: 1.0
max_grad_norm: 10.0
huber_delta: 10.0
adam_eps: 1.0e-5
hidden: [64, 64]
activation: relu
feature_norm: true
value_norm: true
recurrent: false
gru_features: 64
chunk_len: 10
