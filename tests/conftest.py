"""Shared test setup, for every xdist worker and every CLI subprocess the tests start (they
inherit the environment):

- one persistent XLA compilation cache for the whole run, so that a program one test compiled is
  loaded, not compiled again, by the next (most of the suite's time is XLA compiling the same tiny
  configurations);
- in the default run (``-m 'not slow'``), XLA's backend optimisation level 0: its tests run a few
  updates of tiny configurations, so compiling them is most of their cost and running them a
  little of it. ``-m slow`` keeps XLA's default level: its MJX rollouts and longer trainings are
  mostly running time, which level 0 makes many times slower. (The library's own runs,
  benchmarks and result files always use the default level.)
"""

import os
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "xla"),
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# no Python tracebacks in the lowered programs' locations: lowering is a part of every test's
# cost, and the cache key does not depend on them
os.environ.setdefault("JAX_TRACEBACK_IN_LOCATIONS_LIMIT", "-1")
os.environ.setdefault("JAX_INCLUDE_FULL_TRACEBACKS_IN_LOCATIONS", "false")


def pytest_configure(config):
    # before any test module imports jax (XLA reads its flags when the backend starts)
    default_run = "not slow" in (config.getoption("markexpr") or "")
    if default_run and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
        ).strip()
    from pse_jax.threefry_cpu import use_unrolled_threefry_on_cpu

    use_unrolled_threefry_on_cpu()  # as the command lines do; importing pse_jax does not
