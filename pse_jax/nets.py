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

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ACTIVATIONS = {"relu": nn.relu, "tanh": nn.tanh}


def orthogonal_dense(features: int, gain: float) -> nn.Dense:
    """A dense layer with orthogonal weights of ``gain`` and zero biases
    (MAPPO's initialisation)."""
    return nn.Dense(
        features, kernel_init=nn.initializers.orthogonal(gain), bias_init=nn.initializers.zeros
    )


LN_EPSILON = 1e-6  # nn.LayerNorm's


def standardize(x: jax.Array, extra: int = 0) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """``((x - mean) / std, (mean, 1 / std))`` over the last axis of ``x [..., d]``, as
    ``nn.LayerNorm`` computes them (``E[x^2] - E[x]^2`` clipped at 0, epsilon 1e-6), each
    statistic ``[..., 1]``. ``extra``: the statistics of ``x`` followed by a one-hot of that
    length (it adds 1 to the sum and to the sum of squares, whichever entry is hot).

    The row sums are matrix-vector products: XLA on the CPU lowers a reduction's row sums
    through a reduce-window, several times slower."""
    d, hot = x.shape[-1] + extra, (1.0 if extra else 0.0) / (x.shape[-1] + extra)
    avg = jnp.full((x.shape[-1], 1), 1.0 / d, x.dtype)
    mean = x @ avg + hot
    var = jnp.maximum(0.0, (x * x) @ avg + hot - mean * mean)
    inv_std = jax.lax.rsqrt(var + LN_EPSILON)
    return (x - mean) * inv_std, (mean, inv_std)


def norm_affine(x: jax.Array, norm, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """``Dense(LayerNorm(x))`` for ``norm = (scale, shift)``, as
    ``x_hat @ (scale * kernel) + (shift @ kernel + bias)``: the standardised input ``x_hat``
    does not depend on parameters, so the backward pass needs no gradient with respect to the
    layer's input, and the norm's parameters get theirs from the ``[d, h]`` kernel gradient."""
    scale, shift = norm
    return standardize(x)[0] @ (scale[:, None] * kernel) + (shift @ kernel + bias)


class _NormParams(nn.Module):
    """The ``scale`` and ``bias`` of an ``nn.LayerNorm`` of the same name, returned
    rather than applied."""

    @nn.compact
    def __call__(self, features: int):
        scale = self.param("scale", nn.initializers.ones, (features,), jnp.float32)
        return scale, self.param("bias", nn.initializers.zeros, (features,), jnp.float32)


class LayerNorm(nn.Module):
    """``nn.LayerNorm`` (the same parameters and arithmetic) with ``standardize``'s statistics."""

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (d,), jnp.float32)
        shift = self.param("bias", nn.initializers.zeros, (d,), jnp.float32)
        return standardize(x)[0] * scale + shift


class Torso(nn.Module):
    """An MLP; with ``feature_norm`` a layer norm of its input, folded into the first layer
    (``norm_affine``). The parameters are those of ``nn.LayerNorm`` and ``nn.Dense`` layers."""

    hidden: Sequence[int]
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        norm, layers = _torso_params(self.hidden, self.feature_norm, x.shape[-1])
        if norm is not None and not layers:
            return standardize(x)[0] * norm[0] + norm[1]
        for j, (kernel, bias) in enumerate(layers):
            x = act(
                norm_affine(x, norm, kernel, bias)
                if j == 0 and norm is not None
                else x @ kernel + bias
            )
        return x


def _torso_params(hidden: Sequence[int], feature_norm: bool, features: int):
    """``Torso``'s parameters on an input of ``features``, created in the calling module (as
    ``nn.LayerNorm`` and ``nn.Dense`` children would be): the norm's ``(scale, bias)`` or
    ``None``, and each hidden layer's ``(kernel, bias)``."""
    norm = _NormParams(name="LayerNorm_0")(features) if feature_norm else None
    widths = (features,) + tuple(hidden)
    gain = nn.initializers.orthogonal(np.sqrt(2))
    return norm, [
        DenseParams(h, True, gain, name=f"Dense_{j}")(widths[j]) for j, h in enumerate(hidden)
    ]


class DenseParams(nn.Module):
    """The kernel (and bias) of an ``nn.Dense`` of the same name, created as it creates them
    (same shapes, initialisers and PRNG streams) but returned rather than applied."""

    features: int
    use_bias: bool
    kernel_init: nn.initializers.Initializer

    @nn.compact
    def __call__(self, in_features: int):
        kernel = self.param("kernel", self.kernel_init, (in_features, self.features), jnp.float32)
        bias = (
            self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
            if self.use_bias
            else None
        )
        return kernel, bias


class _GRUWeights(nn.Module):
    """``nn.GRUCell``'s parameters (``ir iz in hr hz hn``, same tree and initialisation), stacked
    as ``W_i [d, 3h]``, ``b_i [3h]``, ``W_h [h, 3h]``, ``b_h [3h]`` in gate order r, z, n."""

    features: int

    @nn.compact
    def __call__(self, in_features: int):
        h = self.features
        lecun, orth = nn.initializers.lecun_normal(), nn.initializers.orthogonal()
        inp = [DenseParams(h, True, lecun, name=g)(in_features) for g in ("ir", "iz", "in")]
        rec = [DenseParams(h, g == "hn", orth, name=g)(h) for g in ("hr", "hz", "hn")]
        w_i = jnp.concatenate([k for k, _ in inp], axis=1)
        b_i = jnp.concatenate([b for _, b in inp])
        w_h = jnp.concatenate([k for k, _ in rec], axis=1)
        b_h = jnp.concatenate([jnp.zeros((2 * h,), jnp.float32), rec[2][1]])
        return w_i, b_i, w_h, b_h


def _gru_gates(w_h, b_h, h, x_r, x_z, x_n, reset):
    """One GRU step (``nn.GRUCell``'s arithmetic) after zeroing ``h`` where ``reset``: the new
    state and what the backward pass needs (the state read, the gates r, z, n and
    ``W_hn h + b_hn``)."""
    f = h.shape[-1]
    h_read = jnp.where(reset[..., None], jnp.zeros_like(h), h)
    hp = h_read @ w_h + b_h
    r = nn.sigmoid(x_r + hp[..., :f])
    z = nn.sigmoid(x_z + hp[..., f : 2 * f])
    n = jnp.tanh(x_n + r * hp[..., 2 * f :])
    return (1.0 - z) * n + z * h_read, (h_read, r, z, n, hp[..., 2 * f :])


@jax.custom_vjp
def gru_scan(h0, x_r, x_z, x_n, resets, w_h, b_h):
    """A GRU over time: ``h0 [B, h]``, the input projections of the three gates
    ``x_r, x_z, x_n [L, B, h]``, ``resets [L, B]``, recurrent weights ``w_h [h, 3h]`` and
    ``b_h [3h]`` (gate order r, z, n) -> ``(h_L, hs [L, B, h])``.

    Two things make it fast on CPU. The gates' inputs are separate arrays: sliced out of one
    ``[L, B, 3h]`` array inside the loop, XLA fuses the per-step slice into the gate arithmetic
    and runs it several times slower. And the backward pass is written out so that the weight
    gradients are one matmul over all steps after the reverse loop: differentiating the loop
    accumulates ``dW_h`` in the loop's carry, copied at every step.
    """

    def step(h, inp):
        h, _ = _gru_gates(w_h, b_h, h, *inp)
        return h, h

    return jax.lax.scan(step, h0, (x_r, x_z, x_n, resets))


def _gru_scan_fwd(h0, x_r, x_z, x_n, resets, w_h, b_h):
    def step(h, inp):
        h, saved = _gru_gates(w_h, b_h, h, *inp)
        return h, (h, saved)

    h_last, (hs, saved) = jax.lax.scan(step, h0, (x_r, x_z, x_n, resets))
    return (h_last, hs), (saved, resets, w_h)


def _gru_scan_bwd(residuals, cotangents):
    (h_read, r, z, n, hn), resets, w_h = residuals
    d_last, d_hs = cotangents
    w_h_t = w_h.T  # once: written in the loop, XLA copies the transpose out at every step

    def step(g, inp):
        d_h, h_read, r, z, n, hn, reset = inp
        g = g + d_h  # dLoss/dh_t: from the output at t and from step t + 1
        dn = g * (1.0 - z) * (1.0 - n * n)
        dz = g * (h_read - n) * z * (1.0 - z)
        dr = dn * hn * r * (1.0 - r)
        d_read = g * z + jnp.concatenate([dr, dz, dn * r], axis=-1) @ w_h_t
        return jnp.where(reset[..., None], jnp.zeros_like(d_read), d_read), (dr, dz, dn)

    d_h0, (dr, dz, dn) = jax.lax.scan(
        step, d_last, (d_hs, h_read, r, z, n, hn, resets), reverse=True
    )
    f = h_read.shape[-1]
    d_hp = jnp.concatenate([dr, dz, dn * r], axis=-1).reshape(-1, 3 * f)
    return d_h0, dr, dz, dn, None, h_read.reshape(-1, f).T @ d_hp, d_hp.sum(axis=0)


gru_scan.defvjp(_gru_scan_fwd, _gru_scan_bwd)


class ResetGRU(nn.Module):
    """A GRU over time ``[L, B, d] -> [L, B, h]`` that zeroes its state wherever ``reset`` is true.

    ``nn.GRUCell``'s arithmetic and parameters (so checkpoints and seeds carry over), arranged
    for speed: the input projections of all ``L`` steps are one matmul before the loop, each step
    one ``[B, h] @ [h, 3h]`` matmul and the gates (``gru_scan``).
    """

    features: int

    @nn.compact
    def __call__(self, carry, xs):
        x, reset = xs
        w_i, b_i, w_h, b_h = _GRUWeights(self.features, name="GRUCell_0")(x.shape[-1])
        x_proj = x @ w_i + b_i
        f = self.features
        return gru_scan(
            carry, x_proj[..., :f], x_proj[..., f : 2 * f], x_proj[..., 2 * f :], reset, w_h, b_h
        )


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
        logits = orthogonal_dense(self.n_actions, 0.01)(x)
        return hidden, logits

    def initial_hidden(self, batch_shape) -> jax.Array:
        size = self.gru_features if self.recurrent else 1
        return jnp.zeros(tuple(batch_shape) + (size,), jnp.float32)


def agent_first_layer(state, n_agents: int, kernel, bias, norm=None) -> jax.Array:
    """``[..., N, h]``: the affine layer ``(kernel [d_s + N, h], bias [h])`` applied to
    ``[s; onehot(i)]`` for every agent ``i`` and state ``s [..., d_s]``, after a layer norm of
    that input when ``norm = (scale, shift)`` is given, without building the ``N`` inputs.

    A one-hot adds 1 to the sum and to the sum of squares of the input whatever ``i``, so the
    normalisation statistics are the agents' common ones (``standardize(s, extra=N)``); the
    state's part is one matmul per state (the norm folded in as ``norm_affine`` does), and agent
    ``i`` adds its own row of ``kernel``, scaled as the normalisation scales its one-hot entry.
    """
    d_s = state.shape[-1]
    k_s, k_e = kernel[:d_s], kernel[d_s:]
    if norm is None:
        return (state @ k_s + bias)[..., None, :] + k_e
    scale, shift = norm
    s_hat, (mean, inv_std) = standardize(state, extra=n_agents)
    base = (
        s_hat @ (scale[:d_s, None] * k_s)
        + (shift @ kernel + bias)
        - (inv_std * mean) * (scale[d_s:] @ k_e)
    )
    return base[..., None, :] + inv_std[..., None] * (scale[d_s:, None] * k_e)


class _CriticTorso(nn.Module):
    """The parameters of ``Torso(hidden, feature_norm)`` on an input of ``features``: the layer
    norm's ``(scale, bias)`` (or ``None``) and each hidden layer's ``(kernel, bias)``."""

    hidden: Sequence[int]
    feature_norm: bool

    @nn.compact
    def __call__(self, features: int):
        return _torso_params(self.hidden, self.feature_norm, features)


class Critic(nn.Module):
    """``V(s, i)`` of every agent: ``global_state [..., d_s] -> values [..., n_agents]``.

    Agent ``i``'s value is an MLP on ``[s; onehot(i)]`` (layer-normalised with ``feature_norm``;
    the parameters are those of ``Torso`` and a head on that input). It is computed without
    the ``N`` concatenations: ``agent_first_layer`` is one matmul per state, the later layers run
    per agent.
    """

    n_agents: int
    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, global_state):
        n = self.n_agents
        norm, layers = _CriticTorso(self.hidden, self.feature_norm, name="Torso_0")(
            global_state.shape[-1] + n
        )
        width = self.hidden[-1] if self.hidden else global_state.shape[-1] + n
        affines = layers + [
            DenseParams(1, True, nn.initializers.orthogonal(1.0), name="Dense_0")(width)
        ]
        x = agent_first_layer(global_state, n, *affines[0], norm)
        for kernel, bias in affines[1:]:
            x = ACTIVATIONS[self.activation](x) @ kernel + bias
        return x[..., 0]


class RecurrentQ(nn.Module):
    """QMIX's shared agent network: ``obs -> MLP -> GRU -> Q-values``.

    ``apply(params, hidden [B, h], obs [L, B, d], resets [L, B])`` returns
    ``(hidden_seq [L, B, h], q [L, B, A])``: ``hidden_seq[t]`` is the state
    after reading ``obs[t]``.
    """

    n_actions: int
    hidden: Sequence[int] = (64,)
    gru_features: int = 64
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, hidden, obs, resets):
        _, hs = ResetGRU(self.gru_features)(
            hidden, (Torso(self.hidden, self.activation, self.feature_norm)(obs), resets)
        )
        return hs, orthogonal_dense(self.n_actions, 1.0)(hs)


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
            state = LayerNorm()(state)

        def hyper(out, gain=1.0):
            return nn.Sequential(
                [
                    orthogonal_dense(self.hyper_hidden, np.sqrt(2)),
                    nn.relu,
                    orthogonal_dense(out, gain),
                ]
            )

        w1 = jnp.abs(hyper(n * self.embed)(state)).reshape(state.shape[:-1] + (n, self.embed))
        b1 = orthogonal_dense(self.embed, 1.0)(state)
        # the output layer starts near zero, so that Q_tot starts near zero whatever the state scale
        w2 = jnp.abs(hyper(self.embed, self.out_gain)(state))
        v = hyper(1, self.out_gain)(state)[..., 0]
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", q, w1) + b1)
        return jnp.einsum("...e,...e->...", hidden, w2) + v


class ActionCritic(nn.Module):
    """MADDPG's ``Q(s, a_1..a_N, i)``: with ``feature_norm`` the global state is layer-normalised on
    its own before the joint action and the agent's one-hot id join it (normalising them together
    would let tens-of-units positions drown the 0/1 action features, leaving Q nearly blind to
    actions)."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"
    feature_norm: bool = True

    @nn.compact
    def __call__(self, global_state, joint_action, agent_onehot):
        state = LayerNorm()(global_state) if self.feature_norm else global_state
        x = jnp.concatenate([state, joint_action, agent_onehot], axis=-1)
        x = Torso(self.hidden, self.activation, feature_norm=False)(x)
        return orthogonal_dense(1, 1.0)(x)[..., 0]
