# Plain algorithm: no augmentation, no consistency loss.
mode: none
weight: 0.0
weight_end: 0.0
schedule: fixed
value_weight: 0.0
