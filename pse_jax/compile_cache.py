"""The persistent XLA compilation cache of the command lines (``compile_cache=true``, the
default): a config compiled once starts again in seconds, in this process or the next.

``enable()`` points JAX at ``PSE_JAX_CACHE`` (default ``~/.cache/pse_jax/xla``) unless the
process already chose a folder (``JAX_COMPILATION_CACHE_DIR``, as the test suite does) and keeps
programs that took at least a second to compile. The folder is not capped (JAX's cap needs the
``filelock`` package); delete it to free the space. ``loading()`` wraps a compile: it counts the
programs the cache served, and keeps the C++ warning jaxlib logs for each one it loads ("Assume
version compatibility. PjRt-IFRT does not track XLA executable versions", nothing a user can act
on) off the terminal; errors still show.
"""

from __future__ import annotations

import contextlib
import os

_HITS = "/jax/compilation_cache/cache_hits"
_counts = {"hits": 0}
_listening = False


def folder() -> str:
    import jax

    return jax.config.jax_compilation_cache_dir or os.environ.get(
        "PSE_JAX_CACHE", os.path.expanduser("~/.cache/pse_jax/xla")
    )


def enable() -> str:
    """Turn the cache on; returns its folder."""
    global _listening
    import jax

    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", folder())
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    if not _listening:

        def count(event, **_):
            if event == _HITS:
                _counts["hits"] += 1

        jax.monitoring.register_event_listener(count)
        _listening = True
    return jax.config.jax_compilation_cache_dir


@contextlib.contextmanager
def loading():
    """Around a compile with the cache on: yields a function giving the programs the cache has
    served since the ``with`` began; jaxlib's C++ warnings are held back meanwhile."""
    import jax

    start = _counts["hits"]
    jax.config.update("jax_logging_level", "ERROR")
    try:
        yield lambda: _counts["hits"] - start
    finally:  # C++ warnings back (NOTSET alone would leave them off), JAX's loggers as they were
        jax.config.update("jax_logging_level", "WARNING")
        jax.config.update("jax_logging_level", "NOTSET")
