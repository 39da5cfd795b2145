# QMIX (train/qmix.py): recurrent agent Q-network, monotonic mixer, double Q, epsilon-greedy.
name: qmix
num_envs: 8
rollout_len: 25        # steps per env per update
buffer_size: 50000     # transitions, the same with and without PSE
batch_size: 16         # sampled sequences per gradient step
seq_len: 60            # steps per sampled sequence (the GRU starts from zero)
burn_in: 10            # first steps of a sequence only warm the GRU up
grad_steps: 4          # gradient steps per update
learning_starts: 50    # steps per buffer stream before learning
lr: 5.0e-4
max_grad_norm: 10.0
adam_eps: 1.0e-5
gamma: 0.99
bootstrap_truncated: true  # bootstrap at the time limit (false: the episode ends there)
target_period: 200     # hard target copy every this many gradient steps (0: Polyak with tau)
tau: 0.005
hidden: [64]
gru_features: 64
mixer_embed: 32
eps_start: 1.0
eps_end: 0.05
eps_anneal: 0.2        # fraction of training over which epsilon anneals
double_q: true
action_step: 0.2      # continuous-action tasks: each action dimension of [-1, 1] at this step
