"""Actor and critic networks (Flax linen): MLP and GRU policies, centralised critic.

All actors share one call signature so that the trainers need no branch on the architecture:
``actor.apply(params, hidden, obs, resets) -> (hidden, logits)`` with time-major
``obs [L, B, d]`` and ``resets [L, B]`` (true where ``obs`` is the first of a new episode, so the
recurrent state is zeroed before it is read). The feed-forward actor ignores ``hidden``.

Initialisation follows MAPPO (Yu et al. 2021, supplement Table 1): orthogonal weights with gain
``sqrt(2)`` in hidden layers, ``0.01`` on the policy head and ``1`` on the value head, zero
biases; "feature normalisation" is a LayerNorm on the network input.
"""

from __future__ import annotations

import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ACTIVATIONS = {"relu": nn.relu, "tanh": nn.tanh}


def _dense(features: int, gain: float) -> nn.Dense:
    return nn.Dense(features, kernel_init=nn.initializers.orthogonal(gain), bias_init=nn.initializers.zeros)


class Torso(nn.Module):
    hidden: Sequence[int]
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, x):
        if self.feature_norm:
            x = nn.LayerNorm()(x)
        act = ACTIVATIONS[self.activation]
        for h in self.hidden:
            x = act(_dense(h, np.sqrt(2))(x))
        return x


class ResetGRU(nn.Module):
    """A GRU scanned over time that zeroes its state wherever ``reset`` is true."""

    features: int

    @functools.partial(
        nn.scan, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0
    )
    @nn.compact
    def __call__(self, carry, xs):
        x, reset = xs
        carry = jnp.where(reset[..., None], jnp.zeros_like(carry), carry)
        carry, y = nn.GRUCell(self.features)(carry, x)
        return carry, y


class Actor(nn.Module):
    n_actions: int
    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"
    feature_norm: bool = True
    recurrent: bool = False
    gru_features: int = 64

    @nn.compact
    def __call__(self, hidden, obs, resets):
        x = Torso(self.hidden, self.activation, self.feature_norm)(obs)
        if self.recurrent:
            hidden, x = ResetGRU(self.gru_features)(hidden, (x, resets))
        logits = _dense(self.n_actions, 0.01)(x)
        return hidden, logits

    def initial_hidden(self, batch_shape) -> jax.Array:
        size = self.gru_features if self.recurrent else 1
        return jnp.zeros(tuple(batch_shape) + (size,), jnp.float32)


class Critic(nn.Module):
    """``V(s, i)``: centralised value of the global state ``s`` for agent ``i`` (one-hot id)."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, global_state, agent_onehot):
        x = jnp.concatenate([global_state, agent_onehot], axis=-1)
        x = Torso(self.hidden, self.activation, self.feature_norm)(x)
        return _dense(1, 1.0)(x)[..., 0]
