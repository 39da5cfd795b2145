"""Run a JaxMARL ``MultiAgentEnv`` with homogeneous agents through our interface (``env=jaxmarl``).

JaxMARL keeps per-agent dicts and one ``done`` flag and resets inside ``step``; here the dicts are
stacked on a leading agent axis, the env is stepped with ``step_env`` (our ``AutoReset`` does the
resets, keeping the final observation), and the adapter counts the steps itself: an episode is
truncated after ``max_steps`` (the inner env's ``max_steps``) steps. With ``done_is_truncation``
(JaxMARL's MPE episodes end only at the time limit) the inner ``done`` is not used — JaxMARL's MPE
raises it one step late, after ``max_steps + 1`` steps; otherwise it becomes ``terminated``. The
global state is the concatenation of every agent's observation (JaxMARL's usual ``world_state``).
Actions must be discrete and every agent must have the same observation size.

The group is the identity unless the user declares one: ``obs_layout``/``state_layout`` (lists of
``pse_jax.symmetry`` blocks) and ``moves`` (displacement of each action) build it like any other
env. ``transform_state`` of JaxMARL's internal state is the identity for the trivial group and
not available for any other (PSE's augmentation acts on observation and state vectors and does
not need it; ``pse_jax.quantify`` does).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Discrete, Environment
from pse_jax.errors import ConfigError
from pse_jax.symmetry import Group, Invariant, build_group, move_action_matrix


@struct.dataclass
class JaxMARLParams:
    """JaxMARL envs take no params pytree; kept for the interface (noise sweeps are not offered)."""

    unused: jax.Array


@struct.dataclass
class JaxMARLState:
    """The inner env's state and the steps taken in this episode (the adapter's time limit)."""

    inner: Any
    t: jax.Array


def _load(scenario: str, kwargs: dict):
    try:
        import jaxmarl
    except ImportError:
        raise ConfigError(
            'env=jaxmarl needs the jaxmarl package: pip install -e ".[bench]"'
        ) from None
    return jaxmarl.make(scenario, **kwargs)


@dataclasses.dataclass(frozen=True, eq=False)
class JaxMARLAdapter(Environment):
    scenario: str = "MPE_simple_spread_v3"
    done_is_truncation: bool = True
    group_name: str = "trivial"
    obs_layout_blocks: Any = None
    state_layout_blocks: Any = None
    moves: Any = None
    env_kwargs: Any = None

    def __post_init__(self):
        inner = _load(self.scenario, dict(self.env_kwargs or {}))
        agents = list(inner.agents)
        spaces = [inner.action_space(a) for a in agents]
        if not all(hasattr(s, "n") for s in spaces) or len({s.n for s in spaces}) != 1:
            raise ConfigError(
                f"{self.scenario}: the adapter needs the same discrete action space for every agent"
            )
        dims = {int(np.prod(inner.observation_space(a).shape)) for a in agents}
        if len(dims) != 1:
            raise ConfigError(
                f"{self.scenario}: agents observe different sizes {sorted(dims)}; the adapter "
                "needs homogeneous agents"
            )
        if self.group_name != "trivial" and (self.obs_layout_blocks is None or self.moves is None):
            raise ConfigError(
                "a non-trivial group on a JaxMARL env needs obs_layout_blocks, state_layout_blocks "
                "and moves"
            )
        object.__setattr__(self, "_inner", inner)
        object.__setattr__(self, "_agents", agents)
        object.__setattr__(self, "_n_actions", spaces[0].n)
        object.__setattr__(self, "_obs_dim", dims.pop())

    # ------------------------------------------------------------------ sizes, group
    @property
    def n_agents(self) -> int:
        return len(self._agents)

    @property
    def obs_dim(self) -> int:
        return self._obs_dim

    @property
    def state_dim(self) -> int:
        return self.n_agents * self._obs_dim

    @property
    def action_space(self) -> Discrete:
        return Discrete(self._n_actions)

    @property
    def max_steps(self) -> int:
        return int(getattr(self._inner, "max_steps", 100))

    def obs_layout(self):
        return self.obs_layout_blocks or [Invariant("obs", self.obs_dim)]

    def state_layout(self):
        return self.state_layout_blocks or [Invariant("state", self.state_dim)]

    def group(self, name: str | None = None) -> Group:
        name = name or self.group_name
        if self.moves is not None:
            actions = lambda rot: move_action_matrix(self.moves, rot)  # noqa: E731
        else:
            actions = lambda rot: np.eye(self._n_actions)  # noqa: E731  (only valid for the trivial group)
        return build_group(
            name, self.obs_layout(), self.state_layout(), actions, self.obs_dim, self.state_dim
        )

    def transform_state(self, state, group: Group, g):
        if group.size == 1:
            return state
        raise NotImplementedError("transform_state is not available for JaxMARL's internal state")

    def default_params(self) -> JaxMARLParams:
        return JaxMARLParams(unused=jnp.zeros(()))

    # ------------------------------------------------------------------ dynamics
    def _stack(self, d):
        return jnp.stack([d[a].reshape(-1) for a in self._agents])

    def reset(self, key, params):
        obs, inner = self._inner.reset(key)
        return self._stack(obs), JaxMARLState(inner=inner, t=jnp.zeros((), jnp.int32))

    def step(self, key, state, actions, params):
        act = {a: actions[i] for i, a in enumerate(self._agents)}
        obs, inner, rewards, dones, _ = self._inner.step_env(key, state.inner, act)
        t = state.t + 1
        terminated = jnp.logical_and(dones["__all__"], not self.done_is_truncation)
        truncated = jnp.logical_and(t >= self.max_steps, jnp.logical_not(terminated))
        reward = jnp.stack([rewards[a] for a in self._agents]).astype(jnp.float32)
        return (
            self._stack(obs),
            JaxMARLState(inner=inner, t=t),
            reward,
            terminated,
            truncated,
            {"metrics": {}},
        )

    def observe(self, state):
        return self._stack(self._inner.get_obs(state.inner))

    def global_state(self, state):
        return self.observe(state).reshape(-1)


def make_jaxmarl(
    scenario: str = JaxMARLAdapter.scenario,  # a JaxMARL env name (jaxmarl.make)
    # treat JaxMARL's done as a time limit (bootstrap through it): its MPE episodes only time out
    done_is_truncation: bool = JaxMARLAdapter.done_is_truncation,
) -> JaxMARLAdapter:
    """``env=jaxmarl`` (needs the bench extra): any JaxMARL MultiAgentEnv with homogeneous agents
    and discrete actions; ``done_is_truncation``: JaxMARL's MPE episodes end only at the time
    limit. The identity group unless one is declared in code."""
    return JaxMARLAdapter(scenario=scenario, done_is_truncation=bool(done_is_truncation))
