"""From ``key=value`` overrides to one typed experiment: what every command-line entry point uses.

Defaults live once, in the frozen dataclasses the code runs on: ``RunConfig`` below (seeds,
budget, logging, checkpoints), each algorithm's ``*Config`` (named in ``train.ALGORITHMS``),
``pse_jax.pse.PSEConfig``, and each env factory's signature (``envs.core``'s registry).
``register_configs`` turns them into Hydra structured configs in the ConfigStore — the groups
``env`` (one node per registered env), ``alg`` (one per algorithm) and ``pse`` (``none``, ``da``,
``pse``) under the primary ``train`` and ``quantify`` configs — so every field can be overridden and
OmegaConf checks its type; an env may also move the run's defaults (``envs.core.run_defaults``:
formation's smaller budget, its inputs without a layer norm, MAPPO's 40 gradient steps per update
there). ``build`` runs once per command and returns an ``Experiment``; ``resume_config`` composes a
run folder's saved config with new overrides. Bad input is a ``UsageError``: one line
on stderr, exit status 2.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import types
import typing
from dataclasses import field
from typing import Any, Optional, Union

from pse_jax.errors import ConfigError, UsageError

GROUPS = ("env", "alg", "pse")
PSE_MODES = {  # the pse group: what each mode sets on top of PSEConfig's defaults
    "none": {"mode": "none", "weight": 0.0, "value_weight": 0.0},
    "da": {"mode": "da", "weight": 0.0, "value_weight": 0.0},
    "pse": {"mode": "pse", "weight": "adaptive"},
}
RESUMABLE = (
    "total_steps",
    "progress",
    "checkpoint_every",
    "logger",
)  # what may change when a run is resumed


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """What a training run is, beside the env, the algorithm and PSE."""

    seeds: int = 4  # trained together in one compiled call (see vmap_runs)
    seed: int = 0  # base seed; seed i uses PRNGKey(seed) split into `seeds` keys
    total_steps: int | float = (
        200_000  # env steps per seed (rounded up to whole chunks of log_every updates)
    )
    log_every: int = 5  # updates per compiled chunk: one progress bar / CSV tick each
    checkpoint_every: float = 60.0  # seconds between checkpoints (also at the end and on Ctrl-C)
    out: str | None = None  # run folder; default runs/<env>-<alg>-<pse>-<date>-<time>
    resume: str | None = (
        None  # a run folder to continue (its saved config is used; total_steps may grow)
    )
    progress: bool = True  # show a progress bar
    # persistent XLA cache (PSE_JAX_CACHE, default ~/.cache/pse_jax/xla): a config compiled once
    # starts again in seconds
    compile_cache: bool = True
    vmap_runs: int | None = (
        None  # runs advanced by one vmap, the rest in sequence; default 1 on CPU, all elsewhere
    )
    # csv | tensorboard (also event files per seed in <run>/tensorboard/, pse_jax.tensorboard) |
    # wandb (also a wandb run per seed, grouped by the run folder, pse_jax.wandb_log)
    logger: str = "csv"

    def __post_init__(self):
        t = self.total_steps
        if not math.isfinite(t) or t <= 0 or float(t) != int(t):
            raise ConfigError(
                f"total_steps must be a positive whole number of env steps, got {t!r}"
            )
        if self.seeds < 1:
            raise ConfigError(f"seeds must be a positive integer, got {self.seeds!r}")
        if self.seed < 0:  # PRNGKey wraps it: seed=-1 would draw the keys of seed=4294967295
            raise ConfigError(f"seed must be a whole number >= 0, got {self.seed!r}")
        if self.log_every < 1:
            raise ConfigError(f"log_every must be a positive integer, got {self.log_every!r}")
        if self.vmap_runs is not None and self.vmap_runs < 1:
            raise ConfigError(
                "vmap_runs must be a positive integer (or null for the default), got "
                f"{self.vmap_runs!r}"
            )
        if self.checkpoint_every < 0:
            raise ConfigError(
                f"checkpoint_every must be a number of seconds >= 0, got {self.checkpoint_every!r}"
            )
        from pse_jax.metrics_log import LOGGERS, check_logger

        if self.logger not in LOGGERS:
            raise ConfigError(f"logger must be one of {', '.join(LOGGERS)}, got {self.logger!r}")
        check_logger(self.logger)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A composed and validated training run: everything a CLI needs to train, resume or render."""

    conf: dict  # the resolved config as saved in the run folder's config.yaml
    run: RunConfig
    env: Any  # envs.core.Environment
    env_params: Any
    alg: Any  # the algorithm's *Config (with total_steps and pse filled in)
    module: Any  # the algorithm's module (make_learner)

    @property
    def group(self):
        return self.env.group(self.alg.pse.group)

    def learner(self):
        return self.module.make_learner(self.alg, self.env, self.env_params)


# ----------------------------------------------------------------------------------------------
# Structured configs from the dataclasses
# ----------------------------------------------------------------------------------------------


def _field_type(hint, default):
    """The OmegaConf-checkable type of a dataclass field or factory argument."""
    if hint is inspect.Parameter.empty or hint is Any:
        hint = type(default) if default is not None else Any
    if hint is tuple or typing.get_origin(hint) is tuple:
        items = default or ()
        return tuple[float, ...] if any(isinstance(x, float) for x in items) else tuple[int, ...]
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (Union, types.UnionType) and args:
        rest = tuple(a for a in args if a is not type(None))
        if float in rest and int not in rest:  # an int is a fine float
            rest = (int,) + rest
        # typing.Union / Optional objects built at runtime from a tuple of types (not annotations)
        inner = rest[0] if len(rest) == 1 else Union[rest]  # noqa: UP007
        return Optional[inner] if type(None) in args else inner  # noqa: UP045
    return hint


def _schema(name: str, fields: list[tuple[str, Any, Any]]):
    """A plain (mutable) dataclass OmegaConf can type-check: ``fields`` of
    ``(name, hint, default)``."""
    spec = []
    for fname, hint, default in fields:
        typ = _field_type(hint, default)
        if isinstance(default, (list, tuple)):
            spec.append((fname, typ, field(default_factory=functools.partial(list, default))))
        else:
            spec.append((fname, typ, field(default=default)))
    return dataclasses.make_dataclass(name, spec)


def dataclass_schema(cls, exclude=(), name: str | None = None, overrides: dict | None = None):
    """The structured config of a frozen config dataclass: its fields, types and defaults
    (``overrides`` replace some defaults; ``name`` adds a leading ``name`` field)."""
    hints = typing.get_type_hints(cls)
    overrides = overrides or {}
    fields = [("name", str, name)] if name is not None else []
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        fields.append((f.name, hints[f.name], overrides.get(f.name, default)))
    return _schema(f"{cls.__name__}Node", fields)


def factory_schema(env_name: str, factory):
    """The structured config of an env: the factory's arguments with their defaults."""
    hints = typing.get_type_hints(factory)
    fields = [("name", str, env_name)]
    for p in inspect.signature(factory).parameters.values():
        fields.append((p.name, hints.get(p.name, inspect.Parameter.empty), p.default))
    return _schema(f"{env_name.title().replace('_', '')}EnvNode", fields)


@functools.cache
def register_configs() -> None:
    """Store the ``env``, ``alg`` and ``pse`` groups and the primary ``train`` config (once)."""
    from hydra.core.config_store import ConfigStore
    from omegaconf import MISSING

    from envs import core
    from pse_jax.pse import PSEConfig
    from train import ALGORITHMS, algorithm

    cs = ConfigStore.instance()
    for env_name in core.registered():
        try:
            build = core.factory(env_name)
        except ImportError:  # an env whose module cannot be imported here is not offered
            continue
        cs.store(group="env", name=env_name, node=factory_schema(env_name, build))
        moved = dict(getattr(build, "run_defaults", {}))
        for alg_name in ALGORITHMS:  # one algorithm's options on this env
            if alg_name in moved:
                cs.store(
                    group="alg_defaults",
                    name=f"{env_name}-{alg_name}",
                    package="_global_",
                    node={"alg": moved.pop(alg_name)},
                )
        cs.store(group="run_defaults", name=env_name, package="_global_", node=moved)
    for alg_name in ALGORITHMS:
        config_cls, _ = algorithm(alg_name)
        cs.store(
            group="alg",
            name=alg_name,
            node=dataclass_schema(config_cls, ("total_steps", "pse"), alg_name),
        )
    for mode, values in PSE_MODES.items():
        cs.store(group="pse", name=mode, node=dataclass_schema(PSEConfig, overrides=values))

    run_fields = [
        (f.name, typing.get_type_hints(RunConfig)[f.name], f.default)
        for f in dataclasses.fields(RunConfig)
    ]
    run_node = _schema("RunNode", run_fields)

    @dataclasses.dataclass
    class TrainNode(run_node):
        # `_self_` first: an env's run_defaults (and the command line) override RunConfig's
        defaults: list[Any] = field(
            default_factory=lambda: [
                "_self_",
                {"env": "wildlife"},
                {"alg": "mappo"},
                {"pse": "pse"},
                {"optional run_defaults": "${env}"},
                {"optional alg_defaults": "${env}-${alg}"},
            ]
        )
        env: Any = MISSING
        alg: Any = MISSING
        pse: Any = MISSING

    cs.store(name="train", node=TrainNode)

    @dataclasses.dataclass
    class QuantifyNode:
        """``python -m pse_jax.quantify``: how much each group element's symmetry breaks."""

        defaults: list[Any] = field(default_factory=lambda: [{"env": "wildlife"}, "_self_"])
        env: Any = MISSING
        levels: list[float] | None = None  # noise levels to sweep; null: the env's own list
        num_samples: int = (
            64  # (s, a) pairs per level and element; states from random-policy rollouts
        )
        samples: int = 32  # next-state samples per side of each triple (K)
        permutations: int = 200  # permutation-test resamples
        gamma: float = 0.99  # discount in the Proposition-1 bound
        seed: int = 0  # key of the random-policy rollouts and the tests' draws
        out: str | None = (
            None  # folder for table.json and breaking.png; default quantify/<env>-<date>-<time>
        )

    cs.store(name="quantify", node=QuantifyNode)


def options(group: str) -> list[str]:
    from hydra.core.config_store import ConfigStore

    register_configs()
    return sorted(n.removesuffix(".yaml") for n in ConfigStore.instance().list(group))


def compose(overrides: list[str], config_name: str = "train") -> dict:
    """The resolved config ``config_name`` under CLI ``overrides``; every bad
    one is a UsageError."""
    from hydra import compose as hydra_compose
    from hydra import initialize
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    register_configs()
    for o in overrides:
        key, _, value = o.partition("=")
        if key in GROUPS and value not in options(key):
            raise UsageError(f"unknown {key} {value!r}: choose one of {', '.join(options(key))}")
    try:
        with initialize(version_base=None, config_path=None):
            cfg = hydra_compose(config_name=config_name, overrides=list(overrides))
    except (HydraException, OmegaConfBaseException) as e:
        line = _unknown_key(overrides, config_name) or _one_line(e)
        if line.startswith("Ambiguous value for argument"):
            line += ": several values make a grid, trained by python -m pse_jax.sweep"
        elif "token recognition error" in line:
            key = line.split(": ", 2)[1].partition("=")[0] if line.count(": ") >= 2 else "key"
            line += f" (quote a value with spaces or non-ASCII letters: \"{key}='...'\")"
        raise UsageError(line) from None
    conf = OmegaConf.to_container(cfg, resolve=True)
    conf.pop("defaults", None)
    return conf


def _unknown_key(overrides: list[str], config_name: str) -> str | None:
    """For the first override naming an option that does not exist: the line saying so, with the
    closest valid names and the options of its section (``None`` when every key exists)."""
    import difflib

    choices = [o for o in overrides if o.partition("=")[0] in GROUPS]
    try:
        base = flatten(compose(choices, config_name))
    except UsageError:
        return None
    for o in overrides:
        key = o.partition("=")[0].lstrip("+~")
        if key in GROUPS or key in base or any(k.startswith(key + ".") for k in base):
            continue
        section, _, leaf = key.rpartition(".")
        names = sorted(k.rpartition(".")[2] for k in base if k.rpartition(".")[0] == section)
        near = [
            f"{section}.{n}" if section else n for n in difflib.get_close_matches(leaf, names, n=2)
        ]
        hint = f"did you mean {' or '.join(near)}? " if near else ""
        where = f"the {section} options" if section else "the top-level options"
        return f"unknown option {key}: {hint}({where}: {', '.join(names)})"
    return None


def _one_line(e: Exception) -> str:
    """Hydra's message for a bad override, with OmegaConf's reason (the type it wanted) after it."""
    first = str(e).strip().splitlines()[0]
    cause = e.__cause__ or e.__context__
    if cause is not None and str(cause).strip():
        reason = str(cause).strip().splitlines()[0]
        if reason not in first:
            return f"{first.rstrip('.')}: {reason}"
    return first


def saved_overrides(saved: dict, leave_out=()) -> list[str]:
    """The overrides that compose a run folder's saved config again: its group choices, then
    every saved value but those of the keys in ``leave_out``."""
    choices = [
        f"env={saved['env']['name']}",
        f"alg={saved['alg']['name']}",
        f"pse={saved['pse']['mode']}",
    ]
    values = [
        f"{k}={_override_value(v)}"
        for k, v in flatten(saved).items()
        if k.split(".")[-1] != "name" and k not in ("pse.mode", "resume") and k not in leave_out
    ]
    return choices + values


# options added after runs were saved, and the value a run saved before had: QMIX and MADDPG
# normalised their inputs before ``alg.feature_norm`` existed for them; PSE read every element's
# image of every sample, left no element out and stored every image in the replay buffer before
# ``pse.images``, ``pse.floor`` and ``pse.replay``
NEWER_OPTIONS = {
    ("alg", "feature_norm"): True,
    ("pse", "images"): "all",
    ("pse", "floor"): 0.0,
    ("pse", "replay"): "images",
}


def resume_config(saved: dict, overrides: list[str]) -> dict:
    """A run folder's saved config under new ``overrides``: composed like a new run from the saved
    choices and values (an option the run predates takes its ``NEWER_OPTIONS`` value, or else its
    default, which is what every other option added since means for a run that predates it), then
    only ``RESUMABLE`` fields may differ from what was saved."""
    saved = {k: dict(v) if isinstance(v, dict) else v for k, v in saved.items()}
    for (section, key), value in NEWER_OPTIONS.items():
        saved.setdefault(section, {}).setdefault(key, value)
    given = [o for o in overrides if not o.startswith("resume=")]
    conf = compose(saved_overrides(saved) + given)
    before, after = flatten(saved), flatten(conf)
    asked = {o.partition("=")[0].lstrip("+~") for o in given}
    for key in sorted(set(before) | set(after)):
        if key not in before and key not in asked:
            continue  # an option added since, at its default: the meaning the run was trained with
        if key not in RESUMABLE + ("resume",) and before.get(key) != after.get(key):
            raise UsageError(f"{key} cannot change on resume (the run keeps its saved config)")
    return conf


def flatten(tree: dict, prefix: str = "") -> dict:
    """``{"env.noise": 3, ...}`` from a nested config (lists kept as they are)."""
    flat = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            flat.update(flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat


def _override_value(v) -> str:
    """A value as Hydra's override grammar reads it back (``null``, lists, quoted strings)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_override_value(x) for x in v) + "]"
    if isinstance(v, str):
        return "'" + v.replace("'", "\\'") + "'"
    return repr(v)


# ----------------------------------------------------------------------------------------------
# Building
# ----------------------------------------------------------------------------------------------


def make_env(env_conf: dict):
    """``(env, default params)`` from the resolved ``env`` config group; bad
    values -> UsageError."""
    from envs import core

    kwargs = dict(env_conf)
    name = kwargs.pop("name")
    try:
        env = core.make(name, **kwargs)
        return env, env.default_params()
    except ConfigError as e:
        raise UsageError(str(e)) from None


def build(conf: dict) -> Experiment:
    """The ``Experiment`` of a resolved ``train`` config (``compose`` or ``resume_config``)."""
    from pse_jax.pse import PSEConfig
    from train import algorithm

    run_keys = {f.name for f in dataclasses.fields(RunConfig)}
    try:
        run = RunConfig(**{k: v for k, v in conf.items() if k in run_keys})
        env, env_params = make_env(conf["env"])
        alg_kw = dict(conf["alg"])
        config_cls, module = algorithm(alg_kw.pop("name"))
        alg_kw = {k: tuple(v) if isinstance(v, list) else v for k, v in alg_kw.items()}
        alg = config_cls(total_steps=int(run.total_steps), pse=PSEConfig(**conf["pse"]), **alg_kw)
        group = env.group(alg.pse.group)  # builds and validates the group against the env's layout
        if alg.pse.mode != "none" and group.size == 1:
            raise ConfigError(
                f"pse={alg.pse.mode} needs a group with more than one element, and this one is the "
                "identity alone (nothing to augment with): use pse=none, or another env.group / "
                "pse.group"
            )
        if alg.pse.augments:
            alg.pse.num_images(group.size)  # pse.images within the group's non-identity elements
        if hasattr(module, "check_env"):  # what the algorithm's learner would refuse for this env
            module.check_env(alg, env)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    return Experiment(conf=conf, run=run, env=env, env_params=env_params, alg=alg, module=module)
