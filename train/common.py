"""Pieces every algorithm shares: the rollout budget, GAE, value normalisation, Gumbel-softmax."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from pse_jax.errors import ConfigError


class RolloutBudget:
    """What every algorithm config shares: a budget of ``total_steps`` env steps per seed spent in
    updates of ``num_envs x rollout_len`` steps, and the check of its counts."""

    def check_counts(self, *names: str) -> None:
        """Counts >= 1 (``names`` besides the rollout's), a finite positive budget and learning
        rate, a discount in (0, 1] and hidden widths >= 1: a ``ValueError`` naming the field."""
        if not (isinstance(self.total_steps, int) and self.total_steps > 0):
            raise ConfigError(f"total_steps must be a whole number > 0, got {self.total_steps}")
        for name in ("num_envs", "rollout_len") + names:
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"lr must be a finite number > 0, got {self.lr}")
        if not 0 < self.gamma <= 1:
            raise ConfigError(f"gamma must be in (0, 1], got {self.gamma}")
        hidden = getattr(self, "hidden", ())
        if any(not isinstance(w, int) or w < 1 for w in hidden):
            raise ConfigError(f"hidden widths must be whole numbers >= 1, got {list(hidden)}")
        pse = getattr(self, "pse", None)
        if pse is not None and pse.adaptive and self.steps_per_update < pse.measure_samples:
            raise ConfigError(
                f"the adaptive PSE measures on pse.measure_samples={pse.measure_samples} steps of "
                f"each rollout, more than its num_envs x rollout_len = {self.steps_per_update}: "
                "lower pse.measure_samples or enlarge the rollout"
            )

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.rollout_len

    @property
    def num_updates(self) -> int:
        return max(1, -(-self.total_steps // self.steps_per_update))


def gae(rewards, values, boot_values, terminated, dones, gamma: float, lam: float):
    """Generalised advantage estimation over a time-major rollout ``[T, ...]``.

    ``boot_values[t]`` is the value of the state reached by step ``t`` *before* any auto-reset, so a
    time limit bootstraps (``terminated`` false) while a true end does not; ``dones`` (either end)
    cuts the recursion between episodes. Returns ``(advantages, returns)``.
    """
    deltas = rewards + gamma * (1.0 - terminated) * boot_values - values

    def body(next_adv, xs):
        delta, done = xs
        adv = delta + gamma * lam * (1.0 - done) * next_adv
        return adv, adv

    _, adv = jax.lax.scan(
        body, jnp.zeros_like(deltas[0]), (deltas, dones.astype(deltas.dtype)), reverse=True
    )
    return adv, adv + values


@struct.dataclass
class ValueNorm:
    """Running mean / variance of value targets with debiasing (MAPPO's ValueNorm)."""

    mean: jax.Array
    mean_sq: jax.Array
    debias: jax.Array
    beta: float = struct.field(pytree_node=False, default=0.99999)

    @classmethod
    def create(cls, beta: float = 0.99999) -> ValueNorm:
        z = jnp.zeros((), jnp.float32)
        return cls(mean=z, mean_sq=z, debias=z, beta=beta)

    def stats(self):
        d = jnp.maximum(self.debias, 1e-5)
        mean = self.mean / d
        var = jnp.maximum(self.mean_sq / d - mean**2, 1e-2)
        return mean, jnp.sqrt(var)

    def update(self, x) -> ValueNorm:
        b = self.beta
        return self.replace(
            mean=b * self.mean + (1 - b) * x.mean(),
            mean_sq=b * self.mean_sq + (1 - b) * jnp.square(x).mean(),
            debias=b * self.debias + (1 - b),
        )

    def normalize(self, x):
        mean, std = self.stats()
        return jnp.where(self.debias > 0, (x - mean) / std, x)

    def denormalize(self, x):
        mean, std = self.stats()
        return jnp.where(self.debias > 0, x * std + mean, x)


def gumbel_softmax(key, logits, temperature: float = 1.0, hard: bool = True):
    """A differentiable sample of a categorical (Jang et al. 2017) as a vector over the last axis.

    ``hard``: the forward value is the one-hot of the sample, the gradient that of the soft
    sample (straight-through estimator), as MADDPG uses for discrete actions.
    """
    gumbel = -jnp.log(-jnp.log(jax.random.uniform(key, logits.shape, minval=1e-10, maxval=1.0)))
    soft = jax.nn.softmax((logits + gumbel) / temperature)
    if not hard:
        return soft
    one_hot = jax.nn.one_hot(jnp.argmax(soft, axis=-1), logits.shape[-1], dtype=soft.dtype)
    return soft + jax.lax.stop_gradient(one_hot - soft)
