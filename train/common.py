"""Pieces every algorithm shares: the rollout budget, GAE, value normalisation, Gumbel-softmax."""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from pse_jax.errors import ConfigError


class Range(NamedTuple):
    """A numeric option's valid values: ``low`` to ``high``, each end allowed or not; ``whole``
    for counts. Infinite ends are never allowed: every option must be a finite number."""

    low: float
    low_ok: bool
    high: float = math.inf
    high_ok: bool = False
    whole: bool = False

    def holds(self, x) -> bool:
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            return False
        if self.whole and float(x) != int(x):
            return False
        above = x >= self.low if self.low_ok else x > self.low
        below = x <= self.high if self.high_ok else x < self.high
        return above and below

    def __str__(self) -> str:
        if self.whole:
            return f"a whole number >= {int(self.low)}"
        if math.isinf(self.high):
            return f"a finite number {'>=' if self.low_ok else '>'} {self.low:g}"
        return (
            f"in {'[' if self.low_ok else '('}{self.low:g}, {self.high:g}"
            f"{']' if self.high_ok else ')'}"
        )


POSITIVE = Range(0.0, False)
NON_NEGATIVE = Range(0.0, True)
FINITE = Range(-math.inf, False)
COUNT = Range(1, True, whole=True)
COUNT_OR_ZERO = Range(0, True, whole=True)
# Every numeric option of every algorithm (MAPPO, QMIX, MADDPG) and its valid values, checked in
# one place (``RolloutBudget.check_ranges``) when a config is built: a value outside makes
# training meaningless (a negative clip range clips every ratio; a gradient-norm cap of 0 zeroes
# every step) and is refused in one line. Relations between options are checked by each config.
RANGES = {
    "num_envs": COUNT,
    "rollout_len": COUNT,
    "update_epochs": COUNT,
    "num_minibatches": COUNT,
    "chunk_len": COUNT,
    "gru_features": COUNT,
    "mpn_rounds": COUNT,
    "buffer_size": COUNT,
    "batch_size": COUNT,
    "grad_steps": COUNT,
    "mixer_embed": COUNT,
    "seq_len": COUNT,
    "burn_in": COUNT_OR_ZERO,
    "learning_starts": COUNT_OR_ZERO,
    "target_period": COUNT_OR_ZERO,
    "lr": POSITIVE,
    "actor_lr": POSITIVE,
    "adam_eps": POSITIVE,
    "max_grad_norm": POSITIVE,  # (a large cap turns clipping off)
    "clip_eps": POSITIVE,
    "huber_delta": POSITIVE,
    "vf_coef": POSITIVE,
    "gumbel_temperature": POSITIVE,
    "action_step": POSITIVE,
    "ent_coef": NON_NEGATIVE,
    "rpp_penalty": NON_NEGATIVE,
    "explore_std": NON_NEGATIVE,
    "actor_reg": NON_NEGATIVE,
    "actor_consistency": NON_NEGATIVE,
    "init_log_std": FINITE,
    "gamma": Range(0.0, False, 1.0, True),
    "gae_lambda": Range(0.0, True, 1.0, True),
    "tau": Range(0.0, False, 1.0, True),
    "eps_start": Range(0.0, True, 1.0, True),
    "eps_end": Range(0.0, True, 1.0, True),
    "eps_anneal": Range(0.0, False, 1.0, True),
}


class RolloutBudget:
    """What every algorithm config shares: a budget of ``total_steps`` env steps per seed spent in
    updates of ``num_envs x rollout_len`` steps, and the check of its options' ranges."""

    def check_ranges(self) -> None:
        """A whole positive budget, every numeric option in its ``RANGES`` entry and hidden
        widths >= 1: a ``ConfigError`` naming the field, its valid values and the value given."""
        if not (isinstance(self.total_steps, int) and self.total_steps > 0):
            raise ConfigError(f"total_steps must be a whole number > 0, got {self.total_steps}")
        for field in dataclasses.fields(self):
            valid = RANGES.get(field.name)
            value = getattr(self, field.name)
            if valid is not None and not valid.holds(value):
                raise ConfigError(f"{field.name} must be {valid}, got {value!r}")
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
