# MADDPG (train/maddpg.py): shared actor, centralised critic Q(s, a_1..a_N, i), Polyak targets.
name: maddpg
num_envs: 8
rollout_len: 25        # steps per env per update
buffer_size: 100000    # transitions, the same with and without PSE
batch_size: 256        # sampled transitions per gradient step
grad_steps: 2          # gradient steps per update
learning_starts: 50    # steps per buffer stream before learning
lr: 1.0e-3             # critic
actor_lr: 1.0e-3
max_grad_norm: 10.0
adam_eps: 1.0e-5
gamma: 0.99
bootstrap_truncated: true  # bootstrap at the time limit (false: the episode ends there)
tau: 0.01              # Polyak step of the target networks
target_period: 0       # > 0: hard copies instead
hidden: [64, 64]
gumbel_temperature: 1.0
explore_std: 0.1       # Gaussian exploration for continuous actions
actor_reg: 1.0e-3
actor_consistency: 0.0  # pse=pse: the actor term relative to the critic term (off: README)
