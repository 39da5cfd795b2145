"""A template environment for pse_jax: agents on a square grid walk to a target cell.

Copy this file to start your own env, and declare it in your package's ``pyproject.toml``:

    [project.entry-points."pse_jax.envs"]
    gather = "gather_env:make_gather"

Then every command reaches it by name: ``python -m pse_jax.train env=gather``, ``sweep``,
``evaluate``, ``render``, ``export``, ``quantify``, ``stats``. docs/add_an_env.md walks through
each part; ``tests/test_env_contract.py`` checks the contract on every registered env.

The task: ``n_agents`` agents and a target start on random cells of a ``size x size`` grid; the
episode ends when an agent stands on the target (reward 1 to every agent, else -0.05 a step).
Under rotations and reflections of the grid about its centre the task is symmetric, unless
``noise`` > 0: each move is then pushed one cell east with probability ``noise / 10``, which
breaks every element that does not fix the east direction.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Discrete, Environment, stack_params
from pse_jax.errors import ConfigError
from pse_jax.symmetry import MOVES_5, Group, Invariant, Vec2

MAX_NOISE = 9


@struct.dataclass
class GatherParams:
    """What a sweep may vmap over (a ``param_fields`` option of the factory)."""

    noise: jax.Array  # 0..9: a move is pushed east with probability noise / 10


@struct.dataclass
class GatherState:
    agents: jax.Array  # (n_agents, 2) int cells
    target: jax.Array  # (2,) int cell
    t: jax.Array  # () int, steps taken


def make_params(noise: float = 0.0) -> GatherParams:
    if not 0 <= noise <= MAX_NOISE:
        raise ConfigError(f"gather noise level must be in [0, {MAX_NOISE}], got {noise}")
    return GatherParams(noise=jnp.float32(noise))


@dataclasses.dataclass(frozen=True)
class Gather(Environment):
    size: int = 5  # odd: the group turns the grid about its centre cell
    n_agents: int = 2
    max_steps: int = 25
    noise: float = 0.0

    action_space = Discrete(5)  # stay, and a step along each axis (MOVES_5)
    moves = MOVES_5  # how the group permutes the actions: it rotates their displacements
    group_name = "d4"  # the env's default group (env.group= overrides it)
    metric_names = ("reached",)  # per-step values summed over an episode (info["metrics"])
    task_metric = "reached"  # the headline number of summaries and tables
    noise_levels = tuple(range(MAX_NOISE + 1))  # what quantify visits by default
    param_fields = ("noise",)  # options that only set default_params(): a sweep's vmap axis

    @property
    def obs_dim(self) -> int:  # the target's offset, then every other agent's
        return 2 * self.n_agents

    @property
    def state_dim(self) -> int:  # every position about the centre, then the time
        return 2 * (self.n_agents + 1) + 1

    def metric_bounds(self):
        return {"reached": (0, 1)}  # intervals stay inside it

    # How the group moves observations and states: one block per slice, in order.
    def obs_layout(self):
        return [Vec2("target")] + [Vec2(f"other{j}") for j in range(self.n_agents - 1)]

    def state_layout(self):
        agents = [Vec2(f"agent{j}") for j in range(self.n_agents)]
        return agents + [Vec2("target"), Invariant("time", 1)]

    def default_params(self) -> GatherParams:
        return make_params(self.noise)

    def reset(self, key, params):
        cells = jax.random.randint(key, (self.n_agents + 1, 2), 0, self.size)
        state = GatherState(agents=cells[:-1], target=cells[-1], t=jnp.zeros((), jnp.int32))
        return self.observe(state), state

    def step(self, key, state: GatherState, actions, params: GatherParams):
        pushed = jax.random.uniform(key, (self.n_agents,)) < params.noise / 10
        move = jnp.asarray(MOVES_5, jnp.int32)[actions]
        move = jnp.where(pushed[:, None], jnp.array([1, 0], jnp.int32), move)
        agents = jnp.clip(state.agents + move, 0, self.size - 1)
        state = GatherState(agents=agents, target=state.target, t=state.t + 1)
        reached = jnp.any(jnp.all(agents == state.target, axis=-1))
        reward = jnp.full((self.n_agents,), jnp.where(reached, 1.0, -0.05), jnp.float32)
        truncated = (state.t >= self.max_steps) & ~reached
        info = {"metrics": {"reached": reached.astype(jnp.float32)}}
        return self.observe(state), state, reward, reached, truncated, info

    def observe(self, state: GatherState):
        """``[n_agents, obs_dim]``: each agent's offset to the target, then to every other agent."""
        n = self.n_agents
        others = np.array([[j for j in range(n) if j != i] for i in range(n)], np.int32)
        offsets = state.agents[others] - state.agents[:, None]  # [n, n - 1, 2]
        to_target = state.target - state.agents
        return jnp.concatenate([to_target, offsets.reshape(n, -1)], -1).astype(jnp.float32)

    def global_state(self, state: GatherState):
        c2 = self.size - 1  # twice the centre, so that positions about it are exact halves
        cells = jnp.concatenate([state.agents, state.target[None]])
        about_centre = (2 * cells - c2).reshape(-1) / 2
        time = (state.t / self.max_steps)[None]
        return jnp.concatenate([about_centre, time]).astype(jnp.float32)

    def transform_state(self, state: GatherState, group: Group, g):
        """Every position turned about the grid centre by element ``g``."""
        rot = group.vec[g].astype(jnp.int32)
        c2 = self.size - 1

        def move(p):
            return ((2 * p - c2) @ rot.T + c2) // 2

        return state.replace(agents=move(state.agents), target=move(state.target))

    def noise_sweeps(self, levels):
        return [
            ("east push (breaks C4 and D4)", self, stack_params([make_params(v) for v in levels]))
        ]


def make_gather(
    size: int = 5,  # grid side, odd
    n_agents: int = 2,  # agents walking to the target
    max_steps: int = 25,  # episode length limit
    noise: float = 0.0,  # 0..9: each move is pushed east with probability noise / 10
) -> Gather:
    """The factory the entry point names: its arguments are the ``env.*`` options."""
    if size % 2 == 0:
        raise ConfigError(f"gather size must be odd (the group turns about the centre), got {size}")
    make_params(noise)  # a bad level is refused here, before anything compiles
    return Gather(size=size, n_agents=n_agents, max_steps=max_steps, noise=noise)
