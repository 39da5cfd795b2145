"""Threefry-2x32 lowered unrolled on CPU, as JAX does on every other platform: the same random
bits, compiled faster.

On CPU, JAX lowers its PRNG hash as a ``fori_loop`` over five rounds (to keep the HLO small);
elsewhere it emits the unrolled rounds as one out-of-line function. Every random draw of a
rollout step (action sampling, env noise, resets, key splits) is then a small while loop of its
own, and XLA compiles those loops more slowly than the out-of-line hash and runs them no faster
(``benchmarks/compile_time.py``). Importing ``pse_jax`` registers the unrolled lowering for CPU.
The bits are identical (``tests/test_prng.py`` checks the Random123 known answers); only the
compiled program changes. It is process-wide, as every JAX lowering rule is. If JAX's internals
move, nothing is registered and JAX's default stays.
"""

from __future__ import annotations

import os

ENV_VAR = "PSE_JAX_ROLLED_THREEFRY"  # set to 1 to keep JAX's rolled CPU lowering (for comparison)


def use_unrolled_threefry_on_cpu() -> bool:
    """Register the unrolled Threefry lowering for CPU; ``False`` when it was not registered."""
    if os.environ.get(ENV_VAR) == "1":
        return False
    try:
        from jax._src import prng
        from jax._src.interpreters import mlir

        mlir.register_lowering(prng.threefry2x32_p, prng._threefry2x32_lowering_rule, platform="cpu", inline=False)
    except (ImportError, AttributeError):
        return False
    return True
