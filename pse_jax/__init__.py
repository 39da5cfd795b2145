"""pse_jax: partial symmetry exploitation (PSE) for cooperative multi-agent RL, in JAX.

Importing it changes nothing in JAX. Its command lines (``pse_jax.cli.run_command``), its test
suite and its benchmarks call ``use_unrolled_threefry_on_cpu()`` first, which compiles JAX's
random-number hash faster on the CPU (``pse_jax/threefry_cpu.py``); a Python program that
trains through the library may call it too.
"""

from pse_jax.threefry_cpu import use_unrolled_threefry_on_cpu

__all__ = ["use_unrolled_threefry_on_cpu"]
