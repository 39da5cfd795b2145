"""A continuous-action env seen through a grid of atomic actions (for QMIX, supplement §6).

Each action dimension of ``[low, high]`` is cut at ``action_step`` intervals (0.2 on [-1, 1]: 11
values) and a discrete action indexes the product grid, ``k^d`` actions per agent (121 for two
wheels). The group's continuous action matrices ``K_g`` become permutations of the grid: ``K_g``
must map grid points onto grid points (signed permutations of the coordinates on a grid symmetric
about zero do), otherwise building the group fails with a ``GroupError``.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import Box, Discrete, Environment, Wrapper
from pse_jax.errors import ConfigError
from pse_jax.symmetry import Group, GroupError


def action_grid(space: Box, step: float) -> np.ndarray:
    """``(k^d, d)``: every grid action, the last dimension varying fastest."""
    count = int(round((space.high - space.low) / step)) + 1
    values = np.linspace(space.low, space.high, count)
    if not np.allclose(np.diff(values), step):
        raise ConfigError(
            f"action_step {step} does not divide the action range [{space.low}, {space.high}] "
            "evenly"
        )
    dims = int(np.prod(space.shape))
    return np.array(list(itertools.product(values, repeat=dims)), np.float32)


def grid_permutations(grid: np.ndarray, mats: np.ndarray) -> np.ndarray:
    """``(G, n, n)`` 0/1 matrices: column ``i`` of element ``g`` is one-hot at the grid index of
    ``K_g grid[i]`` (the convention of ``Group.action``: ``M e_a = e_{K_g a}``)."""
    n = grid.shape[0]
    out = np.zeros((mats.shape[0], n, n), np.float32)
    for g, m in enumerate(mats):
        moved = grid @ m.T
        dist = np.abs(moved[:, None, :] - grid[None, :, :]).max(-1)
        j = dist.argmin(1)
        if not np.all(dist[np.arange(n), j] < 1e-5):
            raise GroupError(f"group element {g} moves action grid points off the grid")
        out[g, j, np.arange(n)] = 1.0
    return out


@dataclasses.dataclass(frozen=True)
class Discretised(Wrapper):
    env: Environment
    action_step: float = 0.2

    def __post_init__(self):
        if not isinstance(self.env.action_space, Box):
            raise ConfigError(
                f"Discretised needs a continuous (Box) action space, got {self.env.action_space}"
            )
        if self.action_step <= 0:
            raise ConfigError(f"action_step must be > 0, got {self.action_step}")

    @functools.cached_property
    def grid(self) -> np.ndarray:
        return action_grid(self.env.action_space, self.action_step)

    @property
    def action_space(self):
        return Discrete(self.grid.shape[0])

    def continuous(self, actions: jax.Array) -> jax.Array:
        """``[..., d]`` continuous actions of grid indices ``[...]``."""
        return jnp.asarray(self.grid)[actions]

    def step(self, key, state, actions, params):
        return self.env.step(key, state, self.continuous(actions), params)

    @functools.cache  # noqa: B019 (envs are frozen, hashable dataclasses kept for the process)
    def group(self, name: str | None = None) -> Group:
        base = self.env.group(name)
        perms = grid_permutations(self.grid, np.asarray(base.action))
        with jax.ensure_compile_time_eval():
            return base.replace(action=jnp.asarray(perms), discrete=True)
