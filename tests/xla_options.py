"""Compile options for the few default tests whose programs mostly run rather than compile.

The default test run compiles at XLA's backend optimisation level 0 (``tests/conftest.py``); a
learning check of tens of thousands of env steps runs several times slower there, so it asks
for XLA's default level for its own program: ``jax.jit(f, compiler_options=RUNTIME_HEAVY)``.
"""

RUNTIME_HEAVY = {"xla_backend_optimization_level": 3}  # XLA's default
