# PSE: augmented samples with their own behaviour log-probs + symmetry-consistency loss.
mode: pse
weight: 0.1          # consistency weight (start value when annealed), or adaptive
weight_end: 0.0      # end value for linear / cosine
schedule: fixed      # fixed | linear | cosine
value_weight: 1.0    # value-invariance term relative to the policy term
# pse.weight=adaptive: weight and augmented-sample share follow the measured breaking (README)
adaptive_max: 0.1    # weight at full trust
adaptive_scale: 1.0  # relative breaking rho at which the trust halves
remeasure_every: 10  # updates between measurements on the agent's own rollout states
measure_samples: 32  # (s, a, g) triples per measurement
