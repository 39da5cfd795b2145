"""QMIX (Rashid et al. 2018) with PSE: a shared recurrent agent Q-network and a monotonic mixer.

Agents share one GRU Q-network over their own observations (parameter sharing; no agent id, the
agents of every task here are interchangeable). The mixer's non-negative weights come from
hypernetworks on the global state, so ``Q_tot`` is monotonic in every agent's Q. Targets are
double Q-learning: the online network picks ``argmax_a Q(o', a)``, the target networks value it,
``y = mean_i r_i + gamma (1 - end) Q_tot^-(s', a*)`` (the team reward is the agents' mean,
as the episode return is). Exploration is epsilon-greedy, annealed linearly from ``eps_start`` to
``eps_end`` over the first ``eps_anneal`` of training.

Replay (our choice where pymarl stores whole episodes): the buffer keeps each env's stream of
steps; a sample is ``seq_len`` consecutive steps, the GRU starts from zero at the sequence start,
is reset at episode starts inside it, and the first ``burn_in`` steps only warm the state up and
are left out of the loss (R2D2's zero-state with burn-in). This needs no padding when episodes
end early (a wildlife capture) and keeps every step usable. The sequences must be long: the GRU
acts on 100-step histories, and one trained only on states a few steps from zero does not
generalise to them (docs/design.md §12).

PSE: ``pse=da`` trains on images of the replayed sequences as well (made when a batch is drawn,
``pse.replay=real``; or stored beside the real ones at the same capacity, ``pse.replay=images``,
supplement §6); ``pse=pse`` adds the consistency term of supplement eq. 10 on ``Q_tot``,
``(Q_tot(s, a) - Q_tot(L_g s, K_g a))^2``, over the drawn images (``pse.images``), with gradients
through both sides.

Continuous-action tasks run through ``envs.discretised.Discretised`` (each action dimension of
[-1, 1] at 0.2 steps, supplement §6).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from envs.core import Box, Discrete, Environment
from envs.discretised import Discretised
from pse_jax import pse as P
from pse_jax.errors import ConfigError
from pse_jax.nets import MonotonicMixer, RecurrentQ
from pse_jax.symmetry import Group
from train.offpolicy import (
    Algorithm,
    OffPolicyConfig,
    episode_end,
    loss_images,
    make_offpolicy_learner,
    td_weights,
)
from train.replay import TRANSITION_ROLES


@dataclasses.dataclass(frozen=True)
class QMIXConfig(OffPolicyConfig):
    num_envs: int = 8
    rollout_len: int = 25
    buffer_size: int = 50_000
    batch_size: int = 16
    grad_steps: int = 4
    learning_starts: int = 50
    lr: float = 5e-4
    target_period: int = 200  # hard target copies, as in pymarl
    hidden: tuple = (64,)  # agent network widths before its GRU
    gru_features: int = 64  # agent network GRU width
    mixer_embed: int = 32  # monotonic mixer's embedding width (hypernetworks of the state)
    seq_len: int = 60  # sampled sequence length (env steps)
    burn_in: int = 10  # steps of a sequence that only warm the GRU up (no loss)
    eps_start: float = 1.0  # epsilon-greedy exploration at the start
    eps_end: float = 0.05  # ... and after eps_anneal of training
    eps_anneal: float = 0.2  # fraction of training over which epsilon anneals
    double_q: bool = True  # double Q-learning targets (online argmax, target value)
    action_step: float = 0.2  # continuous-action tasks: grid step of each action dimension

    def __post_init__(self):
        super().__post_init__()
        if self.burn_in >= self.seq_len:
            raise ConfigError(f"burn_in ({self.burn_in}) must be below seq_len ({self.seq_len})")
        if self.eps_end > self.eps_start:
            raise ConfigError(
                f"eps_end ({self.eps_end}) must be at most eps_start ({self.eps_start})"
            )


def epsilon_greedy(q, key, eps, space):
    """``argmax q`` over the last axis, replaced by a uniformly random action with
    probability ``eps``."""
    k_explore, k_random = jax.random.split(key)
    greedy = jnp.argmax(q, axis=-1)
    return jnp.where(
        jax.random.uniform(k_explore, greedy.shape) < eps,
        space.sample(k_random, greedy.shape),
        greedy,
    )


def epsilon(cfg: QMIXConfig, progress):
    return optax.linear_schedule(cfg.eps_start, cfg.eps_end, cfg.eps_anneal)(progress)


def td_targets(reward, end, next_q_tot, gamma: float):
    """``y = r + gamma (1 - end) Q_tot^-(s', a*)`` (no gradient into the target)."""
    return reward + gamma * (1.0 - end.astype(reward.dtype)) * jax.lax.stop_gradient(next_q_tot)


class QMIXModel(NamedTuple):
    """The static parts ``qmix_loss`` applies: the agent network, the mixer and the group."""

    qnet: RecurrentQ
    mixer: MonotonicMixer
    group: Group
    n_agents: int
    n_actions: int
    max_steps: (
        int  # the env's time limit: time-limit ends in a sequence are at least this far apart
    )


def agent_q(model: QMIXModel, params, obs, start, next_obs=None, fresh=None):
    """``q [L, B, N, A]`` of time-major sequences ``obs [L, B, N, d]`` (the GRU starts from zero
    and is reset where ``start [L, B]``) and, given ``next_obs``, ``q_next [L, B, N, A]``: the
    Q-values of ``next_obs[t]`` read one step on from the state after ``obs[t]``.

    One pass over the sequence extended by ``next_obs[-1]`` gives ``q_next[t] = q[t + 1]`` wherever
    step ``t + 1`` continues step ``t``'s episode (replay sequences are consecutive steps).
    ``fresh [L, B0]`` marks, in the first ``B0 <= B`` sequences, the steps after which an episode
    ended and whose bootstrap is used (a time limit, when it bootstraps): they are read from their
    own state in one more step, batched over at most ``B0 ceil((L - 1) / max_steps)`` of them (time
    limits are ``max_steps`` apart). The other sequences' ``q_next`` holds no such reads.
    At the other ended steps ``q_next`` is the next episode's first Q, which a target multiplies
    by zero.
    """
    n, L, B = model.n_agents, obs.shape[0], obs.shape[1]
    h = model.qnet.gru_features
    ext = obs if next_obs is None else jnp.concatenate([obs, next_obs[-1:]])
    start_ext = start if next_obs is None else jnp.concatenate([start, jnp.zeros_like(start[:1])])
    T = ext.shape[0]
    resets = jnp.broadcast_to(start_ext[..., None], (T, B, n)).reshape(T, B * n)
    h0 = jnp.zeros((B * n, h), jnp.float32)
    hs, q = model.qnet.apply(params, h0, ext.reshape(T, B * n, -1), resets)
    q = q.reshape(T, B, n, model.n_actions)
    if next_obs is None:
        return q, None
    q_next = jax.lax.stop_gradient(q[1:])
    budget = 0 if fresh is None else fresh.shape[1] * -(-(L - 1) // model.max_steps)
    if budget > 0:
        # (t, b) of the fresh steps before the last (the last one's next obs is in the extension)
        t, b = jnp.nonzero(fresh.at[-1].set(False), size=budget, fill_value=L)
        h_t = jax.lax.stop_gradient(hs.reshape(T, B, n, h))[t, b].reshape(1, budget * n, h)
        o_t = next_obs[jnp.minimum(t, L - 1), b].reshape(1, budget * n, -1)
        _, q_t = model.qnet.apply(
            jax.lax.stop_gradient(params), h_t[0], o_t, jnp.zeros((1, budget * n), bool)
        )
        q_next = q_next.at[t, b].set(q_t.reshape(budget, n, model.n_actions), mode="drop")
    return q[:L], q_next


def qmix_loss(params, target, batch, key, weight, share, model: QMIXModel, cfg: QMIXConfig):
    """TD loss of a replay sample ``batch`` (``Transition`` s ``[B, seq_len, ...]``) after the
    burn-in plus, for ``pse=pse``, the ``Q_tot`` consistency of supplement eq. 10,
    ``(Q_tot(s, a) - Q_tot(L_g s, K_g a))^2``. ``weight [G]``: each element's consistency weight;
    ``share [G]``: the weight of each element's images (``PSEConfig.element_weights``).

    The images (``offpolicy.loss_images``) ride in the online network's pass over the sample:
    one scan of ``I B`` sequences. With ``pse.replay=real`` (the default) they are TD rows as
    well, each weighted by its data weight, and the target network reads them too; with
    ``pse.replay=images`` the sampled rows (real or stored images) are the TD rows, each weighted
    by its element's share, and the images here serve the consistency term only (they read no
    bootstrap). Returns ``(loss, stats)``."""
    pcfg, group, mixer = cfg.pse, model.group, model.mixer
    B = batch.obs.shape[0]
    images = loss_images(pcfg, group, weight, share, key, B)
    n_images = 1 if images is None else images.element.shape[0]
    td_rows = (
        n_images * B if images is not None and pcfg.replay == "real" else B
    )  # the first td_rows rows have a TD term
    moved = (
        jax.tree_util.tree_map(lambda x: x[None], batch)
        if images is None
        else P.augment_each(group, batch, TRANSITION_ROLES, images.element)
    )  # [I, B, L, ...]
    b = jax.tree_util.tree_map(
        lambda x: jnp.swapaxes(x.reshape((n_images * B,) + x.shape[2:]), 0, 1), moved
    )  # [L, I B, ...]
    w = td_weights(
        pcfg, images, share, batch.element[:, 0]
    )  # [td_rows]: a sequence stays in one element's row
    end = episode_end(cfg, b)
    fresh = (b.done & ~end)[:, :td_rows]  # ended here, and the target bootstraps from the final obs
    next_in = b.next_obs.at[:, td_rows:].set(0.0)  # the consistency's images read no bootstrap
    q_in, q_next = agent_q(model, params["agent"], b.obs, b.start, next_in, fresh)
    t = jax.tree_util.tree_map(lambda x: x[:, :td_rows], b)
    _, tq_next = agent_q(model, target["agent"], t.obs, t.start, t.next_obs, fresh)
    take = lambda q, a: jnp.take_along_axis(q, a[..., None], axis=-1)[..., 0]  # noqa: E731
    q_tot_all = mixer.apply(params["mixer"], take(q_in, b.action), b.gstate)  # [L, I B]
    q_tot = q_tot_all[:, :td_rows]
    a_star = jnp.argmax(q_next[:, :td_rows] if cfg.double_q else tq_next, axis=-1)
    next_q_tot = mixer.apply(target["mixer"], take(tq_next, a_star), t.next_gstate)
    y = td_targets(t.reward.mean(-1), end[:, :td_rows], next_q_tot, cfg.gamma)
    mask = (jnp.arange(cfg.seq_len) >= cfg.burn_in).astype(jnp.float32)[:, None]
    td = jnp.sum(mask * w * jnp.square(q_tot - y)) / (mask.sum() * td_rows)
    if pcfg.mode == "pse" and images is not None:
        per = q_tot_all.reshape(cfg.seq_len, n_images, B)
        # per image and sequence over the burn-in mask; the real rows' own term is zero
        gap = jnp.moveaxis(
            mask[:, :, None] * jnp.square(per - per[:, :1]) / mask.mean(), 0, -1
        )  # [I, B, L]
        consistency, weighted = (
            P.image_sum(images.entropy, gap),
            P.image_sum(images.consistency, gap),
        )
    else:
        consistency = weighted = jnp.zeros(())
    stats = {"td_loss": td, "consistency": consistency, "q_tot": q_tot.mean(), "target": y.mean()}
    return td + weighted, stats


def make_algorithm(cfg: QMIXConfig, env: Environment) -> Algorithm:
    if not isinstance(env.action_space, Discrete):
        raise ConfigError(
            "QMIX needs discrete actions: wrap a continuous env in envs.discretised.Discretised"
        )
    pcfg = cfg.pse
    group = env.group(pcfg.group)
    n, n_act, E = env.n_agents, env.action_space.n, cfg.num_envs
    qnet = RecurrentQ(n_act, cfg.hidden, cfg.gru_features, feature_norm=cfg.feature_norm)
    mixer = MonotonicMixer(cfg.mixer_embed, feature_norm=cfg.feature_norm)
    h0 = lambda batch: jnp.zeros((batch, cfg.gru_features), jnp.float32)  # noqa: E731

    def init_params(key):
        k_q, k_mix = jax.random.split(key)
        return {
            "agent": qnet.init(k_q, h0(n), jnp.zeros((1, n, env.obs_dim)), jnp.zeros((1, n), bool)),
            "mixer": mixer.init(k_mix, jnp.zeros((n,)), jnp.zeros((env.state_dim,))),
        }

    def policy(params, progress):
        eps = epsilon(cfg, progress)

        def act(hidden, key, obs, starts):
            resets = jnp.broadcast_to(starts[:, None], (E, n)).reshape(1, E * n)
            hs, q = qnet.apply(params["agent"], hidden, obs.reshape(1, E * n, -1), resets)
            action = epsilon_greedy(q[0], key, eps, env.action_space)
            return hs[0], action.reshape(E, n).astype(jnp.int32), {"epsilon": eps}

        return act

    def greedy(params):
        def act(hidden, obs):
            hs, q = qnet.apply(params["agent"], hidden, obs[None], jnp.zeros((1, n), bool))
            a = jnp.argmax(q[0], -1)
            return hs[0], env.continuous(a) if isinstance(env, Discretised) else a

        return h0(n), act

    def explore(params):
        eps = epsilon(cfg, 1.0)

        def act(hidden, key, obs):
            hs, q = qnet.apply(params["agent"], hidden, obs[None], jnp.zeros((1, n), bool))
            a = epsilon_greedy(q[0], key, eps, env.action_space)
            return hs[0], env.continuous(a) if isinstance(env, Discretised) else a

        return h0(n), act

    return Algorithm(
        init_params=init_params,
        init_carry=lambda: h0(E * n),
        greedy=greedy,
        explore=explore,
        policy=policy,
        loss=functools.partial(
            qmix_loss, model=QMIXModel(qnet, mixer, group, n, n_act, env.max_steps), cfg=cfg
        ),
        seq_len=cfg.seq_len,
        discrete=True,
    )


def make_learner(cfg: QMIXConfig, env: Environment, env_params=None):
    """The QMIX learner; a continuous-action env is seen through ``Discretised``
    (``action_step``)."""
    if isinstance(env.action_space, Box):
        env = Discretised(env, cfg.action_step)
    return make_offpolicy_learner(cfg, env, env_params, make_algorithm(cfg, env))
