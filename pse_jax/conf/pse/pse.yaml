# PSE (supplement): augmented samples scored by eq. 5's ratio + the symmetry-consistency loss.
mode: pse
ratio: behaviour     # eq. 5: pi(K_g a | L_g o) / pi_old(a | o); transformed: / pi_old(K_g a | L_g o) (ablation)
weight: 0.1          # consistency weight (start value when annealed), or adaptive
weight_end: 0.0      # end value for linear / cosine
schedule: fixed      # fixed | linear | cosine
value_weight: 1.0    # value-invariance term relative to the policy term
# pse.weight=adaptive: every group element's weight and augmented-sample share follow its own measured breaking
adaptive_max: 0.1    # weight of a fully trusted element
adaptive_scale: 1.0  # relative breaking rho at which the trust halves
fade: 0.25           # share of training over which full early trust fades to the measured trust
remeasure_every: 10  # updates between measurements on the agent's own rollout states
measure_samples: 32  # (s, a) pairs per element and measurement
