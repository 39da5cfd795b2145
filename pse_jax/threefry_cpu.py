"""Threefry-2x32 lowered unrolled on CPU, as JAX does on every other platform, except for large
hashes with batched keys: the same random bits, compiled faster.

On CPU, JAX lowers its PRNG hash as a ``fori_loop`` over five rounds (to keep the HLO small);
elsewhere it emits the unrolled rounds as one out-of-line function. Every random draw of a
rollout step (action sampling, env noise, resets, key splits) is then a small while loop of its
own, and XLA compiles those loops more slowly than the out-of-line hash
(``benchmarks/compile_time.py``). ``use_unrolled_threefry_on_cpu()`` (called by this project's
command lines, tests and benchmarks, never on import) registers a CPU lowering that uses the
unrolled hash, except where a hash has at least ``ROLLED_FROM`` outputs and batched keys (one key
per env, broadcast against the counters, as in a vmapped env's noise draw at thousands of envs):
there the unrolled hash ran about half as fast as the loop (``benchmarks/env_throughput.py`` at
noise 1), so JAX's rolled lowering stays. Both lowerings are JAX's own and give the same bits
(``tests/test_prng.py`` checks the Random123 known answers). It is process-wide, as every JAX
lowering rule is. If JAX's internals move, nothing is registered and JAX's default stays.
"""

from __future__ import annotations

import math
import os

ENV_VAR = "PSE_JAX_ROLLED_THREEFRY"  # set to 1 to keep JAX's rolled CPU lowering (for comparison)
ROLLED_FROM = 32768  # outputs of a batched-key hash from which the rolled loop is kept


_registered = []  # whether the lowering is registered in this process (a lowering rule is)


def use_unrolled_threefry_on_cpu() -> bool:
    """Register the CPU lowering described above (once per process); ``False`` when it was not
    registered (``PSE_JAX_ROLLED_THREEFRY=1``, or JAX's internals moved)."""
    if _registered:
        return True
    if os.environ.get(ENV_VAR) == "1":
        return False
    try:
        from jax._src import prng
        from jax._src.interpreters import mlir

        unrolled, rolled = prng._threefry2x32_lowering_rule, prng._threefry2x32_cpu_lowering_rule
    except (ImportError, AttributeError):
        return False

    def lowering(ctx, *args):
        batched_keys = math.prod(ctx.avals_in[0].shape) > 1
        large = math.prod(ctx.avals_out[0].shape) >= ROLLED_FROM
        return (rolled if batched_keys and large else unrolled)(ctx, *args)

    mlir.register_lowering(prng.threefry2x32_p, lowering, platform="cpu", inline=False)
    _registered.append(True)
    return True
