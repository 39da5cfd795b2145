"""pse_jax: partial symmetry exploitation (PSE) for cooperative multi-agent RL, in JAX."""

from pse_jax.threefry_cpu import use_unrolled_threefry_on_cpu

UNROLLED_THREEFRY = use_unrolled_threefry_on_cpu()
