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

``EQMPN`` (``alg.network=eqmpn``) is the same graph with every layer equivariant to the env's
group (``pse_jax.equivariant``): node inputs in the rep the group's observation matrices give the
view, edges in ``R_g``, hidden features ``channels`` copies of the regular representation,
logits in the action rep ``K_g`` and values in the trivial one, so that
``pi(K_g a | L_g o) = pi(a | o)`` and ``V(L_g s) = V(s)`` hold for any weights.

``alg.network=rpp`` is the approximately equivariant rival (a residual pathway prior, after
Finzi et al., NeurIPS 2021): every EQ-MPN layer plus an unconstrained one, ``W = W_eq + s U``,
whose weights a penalty ``lambda ||s U||^2`` (``alg.rpp_penalty``) keeps small. The free path is
written with the prior's scale outside the parameters, ``s = 1 / sqrt(1 + lambda)``
(docs/design.md §18): Adam rescales each parameter's gradient, so a penalty alone would let its
first steps move a free weight by about the learning rate whatever ``lambda`` is.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from pse_jax.equivariant import EquivariantDense, Fields, Rep, field_dim, regular, rep, trivial
from pse_jax.nets import ACTIVATIONS, LN_EPSILON, DenseParams, LayerNorm
from pse_jax.symmetry import Group, Invariant, Vec2


def others(n_agents: int) -> np.ndarray:
    """``[N, N - 1]``: the other agents of each agent, in index order (its offsets' order)."""
    return np.array(
        [[j for j in range(n_agents) if j != i] for i in range(n_agents)], dtype=np.int32
    )


def split_graph(obs: jax.Array, n_agents: int) -> tuple[jax.Array, jax.Array]:
    """``obs [..., N, d] -> (edges [..., N, N - 1, 2], nodes [..., N, d - 2 (N - 1)])``."""
    k = 2 * (n_agents - 1)
    return obs[..., :k].reshape(obs.shape[:-1] + (n_agents - 1, 2)), obs[..., k:]


def graph_error(env) -> str | None:
    """Why ``env``'s observation and global state are not an agent graph (``None`` if they are)."""
    n, obs = env.n_agents, env.obs_layout()
    if (
        len(obs) < n
        or not all(isinstance(b, Vec2) for b in obs[: n - 1])
        or isinstance(obs[n - 1], Vec2)
    ):
        return (
            f"its observation does not start with exactly {n - 1} offsets, one to each other agent"
        )
    state, views = env.state_layout(), n * len(obs)
    if (
        len(state) != views + 1
        or not isinstance(state[-1], Invariant)
        or env.state_dim != n * env.obs_dim + 1
    ):
        return "its global state is not every agent's observation followed by the time"
    return None


def message_sum(first, second, h, edges, act):
    """``sum_j second(act(first([h_i, h_j, e_ij])))`` over each node's ``N - 1`` senders, as
    ``h [..., N, w]`` and ``edges [..., N, N - 1, e]`` give them, for ``first = (W [2w + e, w'],
    b)`` and ``second = (V, c)``: ``[..., N, w'']``. The same sum as the concatenated layers
    computes, with ``W``'s receiver and sender blocks applied once per node rather than once per
    edge, and ``V`` once per node after the sum (it is linear: ``sum_j (V m_j + c) = V sum_j m_j +
    (N - 1) c``)."""
    (w_in, b_in), (w_out, b_out) = first, second
    width, n = h.shape[-1], h.shape[-2]
    receiver, sender = h @ w_in[:width], h @ w_in[width : 2 * width]
    m = act(
        receiver[..., :, None, :] + sender[..., others(n), :] + edges @ w_in[2 * width :] + b_in
    )
    return m.sum(axis=-2) @ w_out + (n - 1) * b_out


class MPN(nn.Module):
    """``obs [..., N, d] -> [..., N, out]`` (module docstring): the node encoder is ``hidden``'s
    MLP on the (layer-normalised with ``feature_norm``) view, the messages and updates are
    two-layer MLPs of width ``hidden[-1]``, the head is linear with gain ``head_gain``. Layers
    are named as ``nn.Dense`` names them in order (``Dense_0``, ...), the message layers
    included, whose parameters (``nets.DenseParams``) ``message_sum`` applies in parts."""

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
        width, names = (
            self.hidden[-1],
            (f"Dense_{i}" for i in range(len(self.hidden) + 4 * self.rounds + 1)),
        )

        def dense(features, g=gain):
            return nn.Dense(
                features,
                kernel_init=nn.initializers.orthogonal(g),
                bias_init=nn.initializers.zeros,
                name=next(names),
            )

        edges, h = split_graph(obs, self.n_agents)
        if self.feature_norm:
            h = LayerNorm()(h)
        for features in self.hidden:
            h = act(dense(features)(h))
        for _ in range(self.rounds):
            orth = nn.initializers.orthogonal(gain)
            first = DenseParams(width, True, orth, name=next(names))(2 * width + edges.shape[-1])
            m = message_sum(
                first, DenseParams(width, True, orth, name=next(names))(width), h, edges, act
            )
            h = h + dense(width)(act(dense(width)(jnp.concatenate([h, m], axis=-1))))
        return dense(self.out, self.head_gain)(act(h))


@dataclasses.dataclass(frozen=True)
class GraphReps:
    """The representations an ``EQMPN`` reads and writes: its node input's fields (in order), the
    edge offsets', the regular rep of its hidden features and its output's."""

    node: tuple[Rep, ...]
    edge: Rep
    hidden: Rep
    out: Rep


def graph_reps(group: Group, n_agents: int, output: str) -> GraphReps:
    """The reps of an env's agent graph under ``group`` (``graph_error(env)`` must be ``None``):
    the node view's from the observation matrices past the offsets, the edges' ``R_g``;
    ``output`` is ``"policy"`` (logits in the action rep, node input the view) or ``"value"``
    (one invariant, node input the view then the time)."""
    k = 2 * (n_agents - 1)
    obs = np.asarray(group.obs)
    view = rep("view", obs[:, k:, k:])
    node = (view,) if output == "policy" else (view, trivial(group.size))
    out = rep("action", np.asarray(group.action)) if output == "policy" else trivial(group.size)
    return GraphReps(
        node=node,
        edge=rep("offset", np.asarray(group.vec)),
        hidden=regular(np.asarray(group.table)),
        out=out,
    )


def equivariant_error(group: Group, hidden: Sequence[int]) -> str | None:
    """Why an ``EQMPN`` of widths ``hidden`` cannot be built for ``group`` (``None`` if it can)."""
    if not group.discrete:
        return "its actions are continuous (EQ-MPN's logits permute by K_g)"
    if any(w % group.size for w in hidden):
        return (
            f"every alg.hidden width must be a multiple of the group's {group.size} elements "
            f"(got {list(hidden)})"
        )
    return None


FREE_PARAMS = ("free_kernel", "free_bias")  # the unconstrained path of an ``RPPDense``


class RPPDense(nn.Module):
    """An ``EquivariantDense`` plus an unconstrained dense layer scaled by ``free_scale``:
    ``x @ (W_eq + s U) + (b_eq + s c)``. The initial variance ``gain^2 / fan_in`` is split
    between the paths, ``1 - s^2`` to the equivariant one and ``s^2`` to the free one, so that
    ``s = 1`` (no penalty) starts as an MPN layer and ``s -> 0`` is an EQ-MPN layer."""

    out_fields: Fields
    in_fields: Fields
    gain: float = 1.0
    free_scale: float = 1.0

    def setup(self):
        s = self.free_scale
        eq_gain = self.gain * math.sqrt(1.0 - s * s)
        self.eq = EquivariantDense(self.out_fields, self.in_fields, eq_gain)
        d_in, d_out = field_dim(self.in_fields), field_dim(self.out_fields)
        self.free_kernel = self.param(
            "free_kernel", nn.initializers.orthogonal(self.gain), (d_in, d_out), jnp.float32
        )
        self.free_bias = self.param("free_bias", nn.initializers.zeros, (d_out,), jnp.float32)

    def weights(self) -> tuple[jax.Array, jax.Array]:
        """``(W [d_in, d_out], b [d_out])``, as ``EquivariantDense.weights``."""
        kernel, bias = self.eq.weights()
        s = self.free_scale
        return kernel + s * self.free_kernel, bias + s * self.free_bias

    def __call__(self, x):
        kernel, bias = self.weights()
        return x @ kernel + bias


def free_path_norm(params) -> jax.Array:
    """``||U||^2 + ||c||^2`` over every ``RPPDense`` of ``params`` (0 without one)."""
    leaves = jax.tree_util.tree_leaves_with_path(params)
    free = [
        jnp.sum(jnp.square(x))
        for path, x in leaves
        if getattr(path[-1], "key", None) in FREE_PARAMS
    ]
    return sum(free, jnp.zeros(()))


def rms_normalise(x, eps: float = LN_EPSILON):
    """``x`` over its root mean square: a scale the group's orthogonal matrices do not change."""
    return x * jax.lax.rsqrt(jnp.mean(jnp.square(x), axis=-1, keepdims=True) + eps)


class EQMPN(nn.Module):
    """``MPN`` with every layer equivariant (module docstring): widths ``hidden`` are features,
    ``hidden[i] / |G|`` copies of the regular rep; ``feature_norm`` divides the view by its root
    mean square (a learned per-feature scale would break the equivariance). With ``free_scale``
    every layer is an ``RPPDense`` of that scale (``alg.network=rpp``)."""

    n_agents: int
    reps: GraphReps
    hidden: Sequence[int] = (64, 64)
    rounds: int = 2
    activation: str = "relu"
    feature_norm: bool = True
    head_gain: float = 0.01
    free_scale: float | None = None

    @nn.compact
    def __call__(self, obs):
        act, gain, reg = ACTIVATIONS[self.activation], math.sqrt(2.0), self.reps.hidden

        def layer(out_fields, in_fields, g=gain):
            if self.free_scale is None:
                return EquivariantDense(out_fields, in_fields, g)
            return RPPDense(out_fields, in_fields, g, self.free_scale)

        edges, h = split_graph(obs, self.n_agents)
        if self.feature_norm:
            h = rms_normalise(h)
        fields = tuple((r, 1) for r in self.reps.node)
        for features in self.hidden:
            h = act(layer(((reg, features // reg.dim),), fields)(h))
            fields = ((reg, features // reg.dim),)
        for _ in range(self.rounds):
            first = layer(fields, fields + fields + ((self.reps.edge, 1),)).weights()
            m = message_sum(first, layer(fields, fields).weights(), h, edges, act)
            u = act(layer(fields, fields + fields)(jnp.concatenate([h, m], axis=-1)))
            h = h + layer(fields, fields)(u)
        return layer(((self.reps.out, 1),), fields, self.head_gain)(act(h))


class MPNActor(nn.Module):
    """MAPPO's actor as an MPN, with ``nets.Actor``'s interface: ``apply(params, hidden [R, 1],
    obs [L, R, d], resets [L, R]) -> (hidden, logits [L, R, A])``, the rows ``R`` agent-major
    innermost (``R = batch * N``, as every caller lays them out). Feed-forward: ``hidden`` and
    ``resets`` pass through unused. With ``reps`` (``graph_reps(group, N, "policy")``) it is an
    ``EQMPN``, with ``free_scale`` too its residual-pathway version."""

    n_agents: int
    n_actions: int
    hidden: Sequence[int] = (64, 64)
    rounds: int = 2
    activation: str = "relu"
    feature_norm: bool = True
    reps: GraphReps | None = None
    free_scale: float | None = None

    @nn.compact
    def __call__(self, hidden, obs, resets):
        L, R, d = obs.shape
        graphs = obs.reshape(L, R // self.n_agents, self.n_agents, d)
        if self.reps is None:
            net = MPN(
                self.n_agents,
                self.n_actions,
                self.hidden,
                self.rounds,
                self.activation,
                self.feature_norm,
            )
        else:
            net = EQMPN(
                self.n_agents,
                self.reps,
                self.hidden,
                self.rounds,
                self.activation,
                self.feature_norm,
                free_scale=self.free_scale,
            )
        logits = net(graphs)
        return hidden, logits.reshape(L, R, self.n_actions)

    def initial_hidden(self, batch_shape) -> jax.Array:
        return jnp.zeros(tuple(batch_shape) + (1,), jnp.float32)


class MPNCritic(nn.Module):
    """MAPPO's critic as an MPN, with ``nets.Critic``'s interface: ``global_state [..., d_s] ->
    values [..., N]``, the state being every agent's observation then the time fraction. With
    ``reps`` (``graph_reps(group, N, "value")``) it is an ``EQMPN`` (invariant values), with
    ``free_scale`` too its residual-pathway version."""

    n_agents: int
    hidden: Sequence[int] = (64, 64)
    rounds: int = 2
    activation: str = "relu"
    feature_norm: bool = True
    reps: GraphReps | None = None
    free_scale: float | None = None

    @nn.compact
    def __call__(self, global_state):
        views, time = global_state[..., :-1], global_state[..., -1:]
        graphs = views.reshape(views.shape[:-1] + (self.n_agents, -1))
        graphs = jnp.concatenate(
            [graphs, jnp.broadcast_to(time[..., None, :], graphs.shape[:-1] + (1,))], axis=-1
        )
        if self.reps is None:
            net = MPN(
                self.n_agents,
                1,
                self.hidden,
                self.rounds,
                self.activation,
                self.feature_norm,
                head_gain=1.0,
            )
        else:
            net = EQMPN(
                self.n_agents,
                self.reps,
                self.hidden,
                self.rounds,
                self.activation,
                self.feature_norm,
                1.0,
                free_scale=self.free_scale,
            )
        values = net(graphs)
        return values[..., 0]
