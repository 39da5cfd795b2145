# PSE: augmented samples with their own behaviour log-probs + symmetry-consistency loss.
mode: pse
weight: 0.1          # consistency weight (start value when annealed)
weight_end: 0.0      # end value for linear / cosine
schedule: fixed      # fixed | linear | cosine
value_weight: 1.0    # value-invariance term relative to the policy term
