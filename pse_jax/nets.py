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


class RecurrentQ(nn.Module):
    """QMIX's shared agent network: ``obs -> MLP -> GRU -> Q-values``.

    ``apply(params, hidden [B, h], obs [L, B, d], resets [L, B], next_obs=None)`` returns
    ``(hidden_seq [L, B, h], q [L, B, A], q_next)``: ``hidden_seq[t]`` is the state after reading
    ``obs[t]``; ``q_next[t]`` (when ``next_obs`` is given) the Q-values of ``next_obs[t]`` read one
    step on from ``hidden_seq[t]`` — the bootstrap of step ``t`` even where the env reset after it.
    """

    n_actions: int
    hidden: Sequence[int] = (64,)
    gru_features: int = 64
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, hidden, obs, resets, next_obs=None):
        torso = Torso(self.hidden, self.activation, self.feature_norm)
        gru = ResetGRU(self.gru_features)
        head = _dense(self.n_actions, 1.0)
        _, hs = gru(hidden, (torso(obs), resets))
        q = head(hs)
        if next_obs is None:
            return hs, q, None
        L, B = obs.shape[:2]
        flat = hs.reshape(L * B, -1)
        _, hn = gru(flat, (torso(next_obs).reshape(1, L * B, -1), jnp.zeros((1, L * B), bool)))
        return hs, q, head(hn).reshape(L, B, -1)


class MonotonicMixer(nn.Module):
    """QMIX mixer: ``Q_tot = elu(q W1 + b1) W2 + V(s)`` with ``W1, W2 >= 0`` from hypernetworks.

    ``apply(params, q [..., N], state [..., d_s]) -> Q_tot [...]``; ``dQ_tot/dq_i >= 0`` by
    construction (absolute values of the hypernetwork outputs), Rashid et al. 2018.
    """

    embed: int = 32
    hyper_hidden: int = 64
    feature_norm: bool = True
    out_gain: float = 0.01

    @nn.compact
    def __call__(self, q, state):
        n = q.shape[-1]
        if self.feature_norm:  # global states hold raw positions (tens of units in the MPE arena)
            state = nn.LayerNorm()(state)
        def hyper(out, gain=1.0):
            return nn.Sequential([_dense(self.hyper_hidden, np.sqrt(2)), nn.relu, _dense(out, gain)])

        w1 = jnp.abs(hyper(n * self.embed)(state)).reshape(state.shape[:-1] + (n, self.embed))
        b1 = _dense(self.embed, 1.0)(state)
        # the output layer starts near zero, so that Q_tot starts near zero whatever the state scale
        w2 = jnp.abs(hyper(self.embed, self.out_gain)(state))
        v = hyper(1, self.out_gain)(state)[..., 0]
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", q, w1) + b1)
        return jnp.einsum("...e,...e->...", hidden, w2) + v


class ActionCritic(nn.Module):
    """MADDPG's ``Q(s, a_1..a_N, i)``: the global state is layer-normalised on its own before the
    joint action and the agent's one-hot id join it (normalising them together would let tens-of-
    units positions drown the 0/1 action features, leaving Q nearly blind to actions)."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"

    @nn.compact
    def __call__(self, global_state, joint_action, agent_onehot):
        x = jnp.concatenate([nn.LayerNorm()(global_state), joint_action, agent_onehot], axis=-1)
        x = Torso(self.hidden, self.activation, feature_norm=False)(x)
        return _dense(1, 1.0)(x)[..., 0]
