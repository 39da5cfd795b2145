"""Action distributions of stochastic policies: categorical for discrete actions, a diagonal
Gaussian with a learned state-independent log-std for continuous ones.

A network's raw output ``out [..., A]`` is the logits or the Gaussian mean. Continuous samples
are clipped to the action box only on their way to the env; log-probabilities are of the raw
sample (the usual PPO treatment). PSE's policy consistency (``docs/design.md``): the KL between
``K_g pi(.|o)`` and ``pi(.|L_g o)`` for categoricals; for Gaussians the squared distance of the
means, ``|K_g mu(o) - mu(L_g o)|^2``, plus that of the log-stds, ``||K_g| log_std - log_std|^2``.
A standard deviation only moves with the permutation part ``|K_g|`` of a signed matrix (a
rotation by 90 degrees swaps the axes' spreads; a sign flip leaves a spread alone), so an
equivariant Gaussian policy scores exactly zero.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.core import Box, Discrete
from pse_jax import pse as P
from pse_jax.errors import ConfigError
from pse_jax.symmetry import Group


class Distribution(NamedTuple):
    discrete: bool
    size: int  # logits (discrete) or action dimensions
    low: float = -1.0
    high: float = 1.0

    def sample(self, key, out, log_std):
        if self.discrete:
            return jax.random.categorical(key, out)
        return out + jnp.exp(log_std) * jax.random.normal(key, out.shape)

    def env_action(self, action):
        return action if self.discrete else jnp.clip(action, self.low, self.high)

    def log_prob(self, out, log_std, action):
        if self.discrete:
            return jnp.take_along_axis(jax.nn.log_softmax(out), action[..., None], axis=-1)[..., 0]
        z = (action - out) * jnp.exp(-log_std)
        return jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)

    def entropy(self, out, log_std):
        if self.discrete:
            logp = jax.nn.log_softmax(out)
            return -(jnp.exp(logp) * logp).sum(-1)
        return jnp.broadcast_to(
            jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e)), out.shape[:-1]
        )

    def consistency(self, group: Group, out, out_transformed, log_std, weights=None):
        """Mean policy consistency; ``out [...]`` on original, ``out_transformed [G, ...]`` on
        transformed observations, ``weights [G]`` per element (``pse.element_mean``)."""
        if self.discrete:
            return P.policy_consistency(group, out, out_transformed, weights)
        # the log-std is state-independent: its own per-element gap, [G]
        log_std_gap = jnp.square(P.transform(jnp.abs(group.action), log_std) - log_std[None]).sum(
            -1
        )
        return P.action_consistency(group, out, out_transformed, weights) + P.element_mean(
            log_std_gap, weights
        )

    def consistency_gap(self, group: Group, element, out, log_std):
        """Per-sample policy consistency ``[I, ...]`` of each image, ``out [I, ...]`` the
        network's output on every image with image 0 the real sample: the KL of ``K_g pi(.|o)``
        from ``pi(.|L_g o)``, or the Gaussian's gap of means plus that of log-stds.
        ``element [I, *b]`` names each image's element; ``None``: image ``g`` is element ``g``
        of the whole group. (A categorical's log-probs are moved, not its logits: log-softmax
        commutes with a permutation, and the log-probs of every image are what the surrogate
        and the entropy compute already; the moved probabilities are the moved log-probs'
        exponential, since ``K_g`` permutes.)"""
        move = (
            (lambda m, x: P.transform(m, x))
            if element is None
            else (lambda m, x: P.transform_each(m, element, x))
        )
        if self.discrete:
            logp = jax.nn.log_softmax(out)
            moved = move(group.action, logp[0])
            return jnp.sum(jnp.exp(moved) * (moved - logp), axis=-1)
        gap = jnp.square(out - move(group.action, out[0])).sum(-1)
        log_std_gap = jnp.square(P.transform(jnp.abs(group.action), log_std) - log_std[None]).sum(
            -1
        )  # [G]
        per = log_std_gap if element is None else log_std_gap[element]
        return gap + per.reshape(per.shape + (1,) * (gap.ndim - per.ndim))


def distribution(space) -> Distribution:
    if isinstance(space, Discrete):
        return Distribution(True, space.n)
    if isinstance(space, Box):
        return Distribution(False, int(space.shape[-1]), float(space.low), float(space.high))
    raise ConfigError(f"unsupported action space {space!r}")
