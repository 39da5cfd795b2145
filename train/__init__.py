"""Algorithms. Each module offers a frozen ``*Config`` dataclass, ``make_learner(cfg, env)`` and
``make_train(cfg, env)``; ``ALGORITHMS`` is the one place that names them."""

import importlib

ALGORITHMS = {
    "mappo": ("train.mappo", "MAPPOConfig"),
    "qmix": ("train.qmix", "QMIXConfig"),
    "maddpg": ("train.maddpg", "MADDPGConfig"),
}


def algorithm(name: str):
    """``(ConfigClass, module)`` of a registered algorithm."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown alg {name!r}: available algorithms are {', '.join(sorted(ALGORITHMS))}")
    module_name, config_name = ALGORITHMS[name]
    module = importlib.import_module(module_name)
    return getattr(module, config_name), module
