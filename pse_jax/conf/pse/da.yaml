# Naive data augmentation: augmented samples scored by eq. 5's ratio, no consistency loss.
mode: da
ratio: behaviour     # eq. 5; transformed: numerator and denominator both on the transformed sample
weight: 0.0
weight_end: 0.0
schedule: fixed
value_weight: 0.0
