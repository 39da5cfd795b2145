"""What the command-line entry points share: Hydra composition, one-line usage errors, env building."""

from __future__ import annotations

from pathlib import Path

CONF_DIR = Path(__file__).parent / "conf"
GROUPS = ("env", "alg", "pse")


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def compose(overrides: list[str], config_name: str):
    """The Hydra config ``config_name`` under CLI overrides, with unknown group options caught first."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    for o in overrides:
        key, _, value = o.partition("=")
        if key in GROUPS and value not in options(key):
            raise UsageError(f"unknown {key} {value!r}: choose one of {', '.join(options(key))}")
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
            return hydra_compose(config_name=config_name, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as e:
        raise UsageError(str(e).strip().splitlines()[0]) from None


def resolve(cfg) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(cfg, resolve=True)


def make_env(env_conf: dict):
    """``(env, default params)`` from the resolved ``env`` config group; bad values -> UsageError."""
    from envs import core

    kwargs = dict(env_conf)
    name = kwargs.pop("name")
    try:
        env = core.make(name, **kwargs)
        return env, env.default_params()
    except (ValueError, TypeError) as e:
        raise UsageError(str(e)) from None
