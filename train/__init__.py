"""Algorithms. Each module offers a frozen ``*Config`` dataclass and ``make_learner(cfg, env,
env_params)`` returning a ``train.learner.Learner``; ``ALGORITHMS`` is the one place that names
them, and ``make_learner`` / ``make_train`` here pick the module from the config's type."""

import importlib

from pse_jax.errors import ConfigError
from train.learner import Learner, scan_updates

ALGORITHMS = {
    "mappo": ("train.mappo", "MAPPOConfig"),
    "qmix": ("train.qmix", "QMIXConfig"),
    "maddpg": ("train.maddpg", "MADDPGConfig"),
}


def algorithm(name: str):
    """``(ConfigClass, module)`` of a registered algorithm."""
    if name not in ALGORITHMS:
        raise ConfigError(
            f"unknown alg {name!r}: available algorithms are {', '.join(sorted(ALGORITHMS))}"
        )
    module_name, config_name = ALGORITHMS[name]
    module = importlib.import_module(module_name)
    return getattr(module, config_name), module


def make_learner(cfg, env, env_params=None) -> Learner:
    """The learner of the algorithm whose config ``cfg`` is (``env_params``: default params)."""
    for name, (_, config_name) in ALGORITHMS.items():
        if type(cfg).__name__ == config_name:
            return algorithm(name)[1].make_learner(cfg, env, env_params)
    raise ValueError(f"{type(cfg).__name__} is not the config of a registered algorithm")


def make_train(cfg, env, env_params=None):
    """One jittable ``train(key) -> (state, metrics[num_updates])``; vmap it over seeds."""
    return scan_updates(make_learner(cfg, env, env_params), cfg.num_updates)
