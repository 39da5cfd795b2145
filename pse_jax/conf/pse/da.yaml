# Naive data augmentation in the PPO ratio (supplement eq. 5): the unstable baseline.
mode: da
weight: 0.0
weight_end: 0.0
schedule: fixed
value_weight: 0.0
