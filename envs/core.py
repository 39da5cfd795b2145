"""The environment interface, spaces, auto-reset with episode statistics, and the registry.

Every per-agent array has a leading agent axis (``obs[n_agents, d_obs]``,
``actions[n_agents]``, ``reward[n_agents]``). Environments are frozen dataclasses holding the
*static* configuration (sizes that fix array shapes); everything that may be swept under ``vmap``
(noise level, probabilities) lives in a ``flax.struct`` ``EnvParams`` pytree.

``step`` returns ``terminated`` and ``truncated`` separately: bootstrapping differs at a time
limit. ``info["metrics"]`` holds per-step scalars whose sum over an episode is an episode metric
(the env emits e.g. ``capture = 1`` on the step of a capture); ``AutoReset`` accumulates them.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import inspect
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from pse_jax.errors import ConfigError
from pse_jax.symmetry import Group, build_group, move_action_matrix

# ----------------------------------------------------------------------------------------------
# Spaces
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Discrete:
    n: int

    def sample(self, key, shape) -> jax.Array:
        """Uniformly random actions ``[*shape]``."""
        return jax.random.randint(key, tuple(shape), 0, self.n)


@dataclasses.dataclass(frozen=True)
class Box:
    low: float
    high: float
    shape: tuple[int, ...]

    def sample(self, key, shape) -> jax.Array:
        """Uniformly random actions ``[*shape, *self.shape]``."""
        return jax.random.uniform(
            key, tuple(shape) + tuple(self.shape), minval=self.low, maxval=self.high
        )


# ----------------------------------------------------------------------------------------------
# Interface
# ----------------------------------------------------------------------------------------------


class Environment(abc.ABC):
    """A cooperative multi-agent environment as pure functions of an explicit state."""

    n_agents: int
    obs_dim: int
    state_dim: int
    max_steps: int  # time limit of an episode (it is truncated there)
    action_space: Discrete | Box
    metric_names: tuple[str, ...] = ()
    # The metric whose episode mean is the task's headline number (capture rate, ...).
    task_metric: str = ""
    # Metrics counted per step whose share of the episode's steps is also reported (evaluate:
    # ``<name>_rate``, e.g. formation's risky-state rate).
    rate_metrics: tuple[str, ...] = ()
    # envs of the random-policy yardstick every summary reports (``random_policy_metrics``), each
    # run for four episodes
    random_baseline_envs: int = 64

    def metric_bounds(self) -> dict[str, tuple]:
        """The range of each metric's episode value, ``{name: (low, high)}`` (``None``: open on
        that side; a metric left out: unbounded). Confidence intervals stay inside it."""
        return {}

    @abc.abstractmethod
    def default_params(self) -> Any: ...

    @abc.abstractmethod
    def reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, Any]: ...

    @abc.abstractmethod
    def step(self, key: jax.Array, state: Any, actions: jax.Array, params: Any):
        """-> ``(obs, state, reward[n], terminated, truncated, info)``."""

    @abc.abstractmethod
    def global_state(self, state: Any) -> jax.Array: ...

    def breaking_state(self, state: Any) -> jax.Array:
        """The features by which the breaking measurement (``pse_jax.breaking``) compares next
        states: the Markov state, whatever the agents and the critic see (default:
        ``global_state``). An env whose global state is a relative view (wildlife's egocentric
        one, blind to the direction of a drift) returns its absolute state here."""
        return self.global_state(state)

    # Displacement of each discrete move action, ``(n_actions, 2)``: how the group permutes actions.
    moves: Any = None
    group_name: str = "c4"

    def obs_layout(self) -> list:
        raise NotImplementedError

    def state_layout(self) -> list:
        raise NotImplementedError

    @functools.cache  # noqa: B019 (envs are frozen, hashable dataclasses kept for the process)
    def group(self, name: str | None = None) -> Group:
        """The group ``name`` (default: the env's) built from ``obs_layout()``, ``state_layout()``
        and ``moves``, and validated against the env's dimensions (a ``GroupError`` says which
        slice does not fit). Envs with other action representations override this."""
        return build_group(
            name or self.group_name,
            self.obs_layout(),
            self.state_layout(),
            functools.partial(move_action_matrix, self.moves),
            self.obs_dim,
            self.state_dim,
        )

    @abc.abstractmethod
    def transform_state(self, state: Any, group: Group, g: jax.Array) -> Any:
        """The env state moved by element ``g`` (an index into ``group``)."""

    # Noise levels a breaking sweep visits by default (``python -m pse_jax.quantify``).
    noise_levels: tuple[float, ...] = ()
    # Factory options that only set ``default_params()``: configs differing only in these share
    # one compiled program, their params a vmap axis (``python -m pse_jax.sweep``).
    param_fields: tuple[str, ...] = ()

    def noise_sweeps(self, levels):
        """``[(label, env, stacked params)]``: the env's noise model over ``levels``, and a variant
        that keeps the symmetry in distribution, for comparison."""
        raise NotImplementedError(f"{type(self).__name__} declares no noise sweeps")

    def observe(self, state: Any) -> jax.Array:
        """``obs[n_agents, d_obs]`` of a state (envs override; used by reset and step)."""
        raise NotImplementedError


class Wrapper(Environment):
    """An env seen through another: everything is the inner env's (``self.env``) unless a
    subclass overrides it. Subclasses are frozen dataclasses with an ``env`` field."""

    env: Environment

    n_agents = property(lambda self: self.env.n_agents)
    obs_dim = property(lambda self: self.env.obs_dim)
    state_dim = property(lambda self: self.env.state_dim)
    max_steps = property(lambda self: self.env.max_steps)
    action_space = property(lambda self: self.env.action_space)
    metric_names = property(lambda self: self.env.metric_names)
    task_metric = property(lambda self: self.env.task_metric)
    rate_metrics = property(lambda self: self.env.rate_metrics)
    metric_bounds = property(lambda self: self.env.metric_bounds)
    random_baseline_envs = property(lambda self: self.env.random_baseline_envs)
    noise_levels = property(lambda self: self.env.noise_levels)
    param_fields = property(lambda self: self.env.param_fields)
    moves = property(lambda self: self.env.moves)
    group_name = property(lambda self: self.env.group_name)

    def default_params(self):
        return self.env.default_params()

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step(self, key, state, actions, params):
        return self.env.step(key, state, actions, params)

    def global_state(self, state):
        return self.env.global_state(state)

    def breaking_state(self, state):
        return self.env.breaking_state(state)

    def observe(self, state):
        return self.env.observe(state)

    def obs_layout(self):
        return self.env.obs_layout()

    def state_layout(self):
        return self.env.state_layout()

    def group(self, name: str | None = None) -> Group:
        return self.env.group(name)

    def transform_state(self, state, group: Group, g):
        return self.env.transform_state(state, group, g)

    def noise_sweeps(self, levels):
        return self.env.noise_sweeps(levels)


# ----------------------------------------------------------------------------------------------
# Auto-reset with episode statistics
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class EpisodeStats:
    episode_return: jax.Array  # running team return (mean over agents) of the current episode
    episode_length: jax.Array
    metrics: dict[str, jax.Array]


@struct.dataclass
class AutoResetState:
    env_state: Any
    stats: EpisodeStats


@dataclasses.dataclass(frozen=True)
class AutoReset:
    """Resets an episode as soon as it ends and reports the finished episode's statistics.

    ``info`` gains ``final_obs`` and ``final_state`` (of the state reached by the step, before any
    reset: needed to bootstrap at a time limit), ``done``, and ``episode`` — the finished
    episode's return, length and summed metrics, valid where ``done`` is true.

    ``step`` is one env; ``step_envs`` steps a batch of envs with the results of ``vmap(step)``
    but computes resets only for the envs that are done (docs/design.md §14).
    """

    env: Environment

    def reset(self, key, params):
        obs, state = self.env.reset(key, params)
        return obs, AutoResetState(state, self._zero_stats())

    def _zero_stats(self):
        return EpisodeStats(
            episode_return=jnp.zeros((), jnp.float32),
            episode_length=jnp.zeros((), jnp.int32),
            metrics={k: jnp.zeros((), jnp.float32) for k in self.env.metric_names},
        )

    def _stats(self, stats: EpisodeStats, reward, info) -> EpisodeStats:
        """The running statistics after a step (``reward [..., n]``)."""
        return EpisodeStats(
            episode_return=stats.episode_return + reward.mean(-1),
            episode_length=stats.episode_length + 1,
            metrics={k: stats.metrics[k] + info["metrics"][k] for k in self.env.metric_names},
        )

    def _info(self, obs, env_state, done, stats):
        return {"final_obs": obs, "final_state": env_state, "done": done, "episode": stats}

    def step(self, key, state: AutoResetState, actions, params, reset_key=None):
        """One env's step; where the episode ended it is reset with ``reset_key`` (default: a key
        split from ``key``, which then steps with the other half)."""
        key_step, key_reset = jax.random.split(key) if reset_key is None else (key, reset_key)
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            key_step, state.env_state, actions, params
        )
        done = jnp.logical_or(terminated, truncated)
        stats = self._stats(state.stats, reward, info)
        reset_obs, reset_state = self.env.reset(key_reset, params)
        new_obs = jnp.where(done, reset_obs, obs)
        new_env_state = jax.tree_util.tree_map(
            lambda r, s: jnp.where(done, r, s), reset_state, env_state
        )
        new_stats = jax.tree_util.tree_map(
            lambda z, s: jnp.where(done, z, s), self._zero_stats(), stats
        )
        out_info = self._info(obs, env_state, done, stats)
        return (
            new_obs,
            AutoResetState(new_env_state, new_stats),
            reward,
            terminated,
            truncated,
            out_info,
        )

    def step_envs(
        self,
        keys,
        state: AutoResetState,
        actions,
        params,
        reset_key,
        reset_chunk: int | None = None,
    ):
        """A batch of envs: env ``i`` steps with ``keys[i]`` and, where its episode ended, is reset
        with ``fold_in(reset_key, i)``; the results are ``vmap(step)``'s with those keys. Resets are
        computed only where an episode ended (docs/design.md §14): when every env is done, all at
        once; when some are, their indices are found and the resets computed for them in chunks of
        ``16 * reset_chunk`` while that many are left, then of ``reset_chunk`` (default
        ``ceil(E / 256)``), and scattered in. One ``params`` for all."""
        num_envs = keys.shape[0]
        small = reset_chunk or -(-num_envs // 256)
        big = 16 * small
        obs, env_state, reward, terminated, truncated, info = jax.vmap(
            self.env.step, in_axes=(0, 0, 0, None)
        )(keys, state.env_state, actions, params)
        done = jnp.logical_or(terminated, truncated)
        stats = self._stats(state.stats, reward, info)
        n_done = done.sum()
        reset = jax.vmap(self.env.reset, in_axes=(0, None))
        reset_keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))

        # Each branch is a while loop that runs once or not at all, not a cond: under a vmap over
        # runs a cond becomes a select and would compute both branches at every step.
        def reset_all(carry):
            return (False, *reset(reset_keys(reset_key, jnp.arange(num_envs)), params))

        def reset_some(carry):
            _, new_obs, new_state = carry
            # indices of the done envs first, then num_envs (out of bounds: dropped by the scatter);
            # long enough that no chunk's slice runs past the end
            order = jnp.nonzero(done, size=num_envs + big, fill_value=num_envs)[0]

            def reset_chunk_of(size):
                def reset_next(carry):
                    start, new_obs, new_state = carry
                    idx = jax.lax.dynamic_slice_in_dim(order, start, size)
                    r_obs, r_state = reset(
                        reset_keys(reset_key, jnp.minimum(idx, num_envs - 1)), params
                    )
                    put = lambda x, r: x.at[idx].set(r, mode="drop")  # noqa: E731
                    return (
                        start + size,
                        put(new_obs, r_obs),
                        jax.tree_util.tree_map(put, new_state, r_state),
                    )

                return reset_next

            carry = (jnp.zeros((), jnp.int32), new_obs, new_state)
            carry = jax.lax.while_loop(lambda c: c[0] + big <= n_done, reset_chunk_of(big), carry)
            _, new_obs, new_state = jax.lax.while_loop(
                lambda c: c[0] < n_done, reset_chunk_of(small), carry
            )
            return False, new_obs, new_state

        carry = jax.lax.while_loop(lambda c: c[0], reset_all, (n_done == num_envs, obs, env_state))
        carry = jax.lax.while_loop(
            lambda c: c[0], reset_some, ((n_done > 0) & (n_done < num_envs), *carry[1:])
        )
        _, new_obs, new_env_state = carry
        new_stats = jax.tree_util.tree_map(
            lambda z, s: jnp.where(done, z, s), self._zero_stats(), stats
        )
        out_info = self._info(obs, env_state, done, stats)
        return (
            new_obs,
            AutoResetState(new_env_state, new_stats),
            reward,
            terminated,
            truncated,
            out_info,
        )

    def global_state(self, state: AutoResetState):
        return self.env.global_state(state.env_state)

    def breaking_state(self, state: AutoResetState):
        return self.env.breaking_state(state.env_state)


def stack_params(params_list):
    """One params pytree with a leading axis from a list (a noise sweep as a ``vmap`` axis)."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *params_list)


# ----------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------

# name -> ("module:factory", optional package it needs). A module is imported only when its env
# is made, so env modules depend on this one and never the other way round.
_REGISTRY: dict[str, tuple[str | Callable[..., Environment], str | None]] = {
    "wildlife": ("envs.wildlife:make_wildlife", None),
    "cooperative_navigation": ("envs.mpe:make_cooperative_navigation", None),
    "predator_prey": ("envs.mpe:make_predator_prey", None),
    "formation": ("envs.formation:make_formation", "mujoco"),
    "jaxmarl": ("envs.jaxmarl:make_jaxmarl", "jaxmarl"),
}


def register(
    name: str, factory: str | Callable[..., Environment], requires: str | None = None
) -> None:
    """Add an env: ``factory`` is a callable or a ``"module:function"`` path (imported when the
    env is first made); ``requires`` names an optional package it needs (``available`` lists the
    env only when that is installed)."""
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is registered twice")
    _REGISTRY[name] = (factory, requires)


def run_defaults(**defaults):
    """Decorator for an env factory whose env wants other run defaults (``total_steps``,
    ``seeds``) than ``pse_jax.experiment.RunConfig``'s, other options of every algorithm
    (``alg={"feature_norm": False}``) or of one (``mappo={"update_epochs": 10}``); the command
    line still overrides them."""

    def deco(factory):
        factory.run_defaults = dict(defaults)
        return factory

    return deco


ENTRY_POINTS = "pse_jax.envs"  # the entry-point group through which another package adds envs


@functools.cache
def _entry_point_envs() -> dict[str, str]:
    """``{name: "module:factory"}`` of the envs other installed packages declare (their
    ``pyproject.toml``: ``[project.entry-points."pse_jax.envs"] name = "module:factory"``). A name
    that is already a built-in env's is refused in one line."""
    from importlib.metadata import entry_points

    found = {}
    for ep in entry_points(group=ENTRY_POINTS):
        if ep.name in _REGISTRY:
            raise ConfigError(
                f"env {ep.name!r} of entry point {ep.value!r} ({ENTRY_POINTS}) has the name of a "
                "built-in env: give it another name"
            )
        found[ep.name] = ep.value
    return found


def _registry() -> dict[str, tuple[str | Callable[..., Environment], str | None]]:
    return {**_REGISTRY, **{n: (v, None) for n, v in _entry_point_envs().items()}}


def registered() -> tuple[str, ...]:
    return tuple(sorted(_registry()))


def available() -> tuple[str, ...]:
    """Registered envs whose optional packages are installed (what benchmarks loop over)."""
    import importlib.util

    return tuple(
        n
        for n, (_, req) in sorted(_registry().items())
        if req is None or importlib.util.find_spec(req) is not None
    )


def factory(name: str) -> Callable[..., Environment]:
    """The factory of a registered env (its module imported now)."""
    import importlib

    registry = _registry()
    if name not in registry:
        raise ConfigError(
            f"unknown env {name!r}: registered envs are {', '.join(sorted(registry))}"
        )
    path = target = registry[name][0]
    if isinstance(path, str):
        module, _, attr = path.partition(":")
        try:
            target = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as e:
            if name in _REGISTRY:  # a built-in env: the ImportError names its missing package
                raise
            raise ConfigError(
                f"env {name!r}: cannot load its factory {path!r} ({ENTRY_POINTS} entry point): "
                f"{type(e).__name__}: {e}"
            ) from None
        if not callable(target):
            raise ConfigError(f"env {name!r}: its factory {path!r} is not callable")
    return target


def bounds_of(env: Environment, name: str) -> tuple | None:
    """The range of metric ``name`` of ``env`` (``Environment.metric_bounds``), with those every
    env shares: an episode's length is in ``[1, max_steps]`` and a ``<metric>_rate`` in
    ``[0, 1]``; ``None`` when unbounded (the return)."""
    if name == "episode_length":
        return (1, env.max_steps)
    if name.endswith("_rate") and name[: -len("_rate")] in env.rate_metrics:
        return (0, 1)
    return env.metric_bounds().get(name)


def make(name: str, **kwargs) -> Environment:
    """Build a registered environment; unknown names and arguments give a clear ``ValueError``."""
    build = factory(name)
    accepted = inspect.signature(build).parameters
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ConfigError(
            f"env {name!r} has no option {', '.join(unknown)}: its options are "
            f"{', '.join(accepted)}"
        )
    env = build(**kwargs)
    if not isinstance(env, Environment):
        raise ConfigError(
            f"env {name!r}: its factory returned a {type(env).__name__}, not an "
            "envs.core.Environment"
        )
    return env
