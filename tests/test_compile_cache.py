"""The persistent compilation cache the CLIs turn on by default (``pse_jax.compile_cache``)."""

import jax
import jax.numpy as jnp

from pse_jax import compile_cache


def test_a_program_compiled_again_is_served_by_the_cache_and_its_warning_held_back(capfd):
    """The second compile of a program (after ``jax.clear_caches``, as in a new process) comes
    from the cache and is counted; jaxlib's C++ warning for the loaded program stays off
    stderr while ``loading()`` is on, and C++ warnings are back after it."""
    folder = compile_cache.enable()
    assert folder and jax.config.jax_compilation_cache_dir == folder

    def f(x):
        for _ in range(40):  # a program worth caching
            x = jnp.tanh(x @ x.T)
        return x.sum()

    x = jnp.ones((16, 16))
    jax.jit(f).lower(x).compile()
    jax.clear_caches()
    capfd.readouterr()
    with compile_cache.loading() as served:
        jax.jit(f).lower(x).compile()
    assert served() == 1
    assert "Assume version compatibility" not in capfd.readouterr().err
    assert jax.config.jax_logging_level == "NOTSET"
