"""Message-passing networks over the fully connected agent graph (supplement §8, after van der Pol
et al.'s MPN): MAPPO's actor and critic for ``alg.network=mpn``.

The graph is read from an observation laid out as ``env=wildlife env.obs=egocentric`` lays it
out: its first ``N - 1`` blocks are the 2-D offsets from the agent to each other agent (in agent
index order), the rest is the agent's own view (the node's input). Each agent's node encodes
its view; ``rounds`` of messages ``m_ij = f(h_i, h_j, e_ij)`` from every other agent ``j`` (edge
feature ``e_ij`` the offset from ``i`` to ``j``) are summed and added to ``h_i`` through an
update MLP; a linear head reads each node. Weights are shared by all agents, so relabelling the
agents relabels the outputs. The critic reads the same graph from a global state that is every
agent's observation followed by the time fraction (that env's global state), the time joining
every node's input.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from pse_jax.nets import ACTIVATIONS, LayerNorm, orthogonal_dense
from pse_jax.symmetry import Invariant, Vec2


def others(n_agents: int) -> np.ndarray:
    """``[N, N - 1]``: the other agents of each agent, in index order (its offsets' order)."""
    return np.array([[j for j in range(n_agents) if j != i] for i in range(n_agents)], dtype=np.int32)


def split_graph(obs: jax.Array, n_agents: int) -> tuple[jax.Array, jax.Array]:
    """``obs [..., N, d] -> (edges [..., N, N - 1, 2], nodes [..., N, d - 2 (N - 1)])``."""
    k = 2 * (n_agents - 1)
    return obs[..., :k].reshape(obs.shape[:-1] + (n_agents - 1, 2)), obs[..., k:]


def graph_error(env) -> str | None:
    """Why ``env``'s observation and global state are not an agent graph (``None`` if they are)."""
    n, obs = env.n_agents, env.obs_layout()
    if len(obs) < n or not all(isinstance(b, Vec2) for b in obs[: n - 1]) or isinstance(obs[n - 1], Vec2):
        return f"its observation does not start with exactly {n - 1} offsets, one to each other agent"
    state, views = env.state_layout(), n * len(obs)
    if len(state) != views + 1 or not isinstance(state[-1], Invariant) or env.state_dim != n * env.obs_dim + 1:
        return "its global state is not every agent's observation followed by the time"
    return None


class MPN(nn.Module):
    """``obs [..., N, d] -> [..., N, out]`` (module docstring): the node encoder is ``hidden``'s
    MLP on the (layer-normalised with ``feature_norm``) view, the messages and updates are
    two-layer MLPs of width ``hidden[-1]``, the head is linear with gain ``head_gain``."""

    n_agents: int
    out: int
    hidden: Sequence[int] = (64, 64)
    rounds: int = 2
    activation: str = "relu"
    feature_norm: bool = True
    head_gain: float = 0.01

    @nn.compact
    def __call__(self, obs):
        act, gain = ACTIVATIONS[self.activation], math.sqrt(2.0)
        width = self.hidden[-1]
        edges, h = split_graph(obs, self.n_agents)
        if self.feature_norm:
            h = LayerNorm()(h)
        for features in self.hidden:
            h = act(orthogonal_dense(features, gain)(h))
        senders = others(self.n_agents)
        for _ in range(self.rounds):
            h_j = h[..., senders, :]  # [..., N, N - 1, w]
            h_i = jnp.broadcast_to(h[..., :, None, :], h_j.shape)
            m = act(orthogonal_dense(width, gain)(jnp.concatenate([h_i, h_j, edges], axis=-1)))
            m = orthogonal_dense(width, gain)(m).sum(axis=-2)
            h = h + orthogonal_dense(width, gain)(act(orthogonal_dense(width, gain)(jnp.concatenate([h, m], axis=-1))))
        return orthogonal_dense(self.out, self.head_gain)(act(h))


class MPNActor(nn.Module):
    """MAPPO's actor as an MPN, with ``nets.Actor``'s interface: ``apply(params, hidden [R, 1],
    obs [L, R, d], resets [L, R]) -> (hidden, logits [L, R, A])``, the rows ``R`` agent-major
    innermost (``R = batch * N``, as every caller lays them out). Feed-forward: ``hidden`` and
    ``resets`` pass through unused."""

    n_agents: int
    n_actions: int
    hidden: Sequence[int] = (64, 64)
    rounds: int = 2
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, hidden, obs, resets):
        L, R, d = obs.shape
        graphs = obs.reshape(L, R // self.n_agents, self.n_agents, d)
        net = MPN(self.n_agents, self.n_actions, self.hidden, self.rounds, self.activation, self.feature_norm)
        logits = net(graphs)
        return hidden, logits.reshape(L, R, self.n_actions)

    def initial_hidden(self, batch_shape) -> jax.Array:
        return jnp.zeros(tuple(batch_shape) + (1,), jnp.float32)


class MPNCritic(nn.Module):
    """MAPPO's critic as an MPN, with ``nets.Critic``'s interface: ``global_state [..., d_s] ->
    values [..., N]``, the state being every agent's observation then the time fraction."""

    n_agents: int
    hidden: Sequence[int] = (64, 64)
    rounds: int = 2
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, global_state):
        views, time = global_state[..., :-1], global_state[..., -1:]
        graphs = views.reshape(views.shape[:-1] + (self.n_agents, -1))
        graphs = jnp.concatenate([graphs, jnp.broadcast_to(time[..., None, :], graphs.shape[:-1] + (1,))], axis=-1)
        net = MPN(self.n_agents, 1, self.hidden, self.rounds, self.activation, self.feature_norm, head_gain=1.0)
        values = net(graphs)
        return values[..., 0]
