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

PSE: ``pse=da`` adds each rollout's transformed copies to the buffer (same capacity);
``pse=pse`` adds as well the consistency term of supplement eq. 10 on ``Q_tot``,
``(Q_tot(s, a) - Q_tot(L_g s, K_g a))^2``, averaged over the group (computed on the non-identity
elements only; the identity's term is zero), with gradients through both sides.

Continuous-action tasks run through ``envs.discretised.Discretised`` (each action dimension of [-1, 1]
at 0.2 steps, supplement §6).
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
from train.offpolicy import Algorithm, OffPolicyConfig, episode_end, make_offpolicy_learner, sample_weights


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
    hidden: tuple = (64,)
    gru_features: int = 64
    mixer_embed: int = 32
    seq_len: int = 60
    burn_in: int = 10
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_anneal: float = 0.2  # fraction of training over which epsilon anneals
    double_q: bool = True
    action_step: float = 0.2  # continuous-action tasks: grid step of each action dimension

    def __post_init__(self):
        super().__post_init__()
        if not 0 <= self.burn_in < self.seq_len:
            raise ConfigError(f"burn_in ({self.burn_in}) must be in [0, seq_len={self.seq_len})")
        if not (0 <= self.eps_end <= self.eps_start <= 1 and 0 < self.eps_anneal <= 1):
            raise ConfigError("need 0 <= eps_end <= eps_start <= 1 and 0 < eps_anneal <= 1")


def epsilon_greedy(q, key, eps, space):
    """``argmax q`` over the last axis, replaced by a uniformly random action with probability ``eps``."""
    k_explore, k_random = jax.random.split(key)
    greedy = jnp.argmax(q, axis=-1)
    return jnp.where(jax.random.uniform(k_explore, greedy.shape) < eps, space.sample(k_random, greedy.shape), greedy)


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
    max_steps: int  # the env's time limit: time-limit ends in a sequence are at least this far apart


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
        _, q_t = model.qnet.apply(jax.lax.stop_gradient(params), h_t[0], o_t, jnp.zeros((1, budget * n), bool))
        q_next = q_next.at[t, b].set(q_t.reshape(budget, n, model.n_actions), mode="drop")
    return q[:L], q_next


def qmix_loss(params, target, batch, key, weight, share, model: QMIXModel, cfg: QMIXConfig):
    """TD loss of a replay sample ``batch`` (``Transition`` s ``[B, seq_len, ...]``) after the
    burn-in, each sequence weighted by its element's ``share [G]``, plus for ``pse=pse`` the
    ``Q_tot`` consistency of every non-identity element weighted by ``weight [G]``.
    Returns ``(loss, stats)``."""
    group, mixer = model.group, model.mixer
    b = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), batch)  # [L, B, ...]
    w = sample_weights(share, b.element[0])  # [B]: a sequence stays in one element's row
    end = episode_end(cfg, b)
    fresh = b.done & ~end  # ended here, and the target bootstraps from the final obs
    consistent = cfg.pse.mode == "pse" and group.size > 1
    B = b.obs.shape[1]
    if consistent:  # the non-identity elements' copies ride in the online pass: one scan of (1 + G1) B sequences
        obs_g = P.augment_obs(group, b.obs)[1:]  # [G-1, L, B, N, d]
        G1 = obs_g.shape[0]
        copies = jnp.moveaxis(obs_g, 0, 1).reshape((cfg.seq_len, G1 * B) + obs_g.shape[3:])
        obs_in, start_in = jnp.concatenate([b.obs, copies], axis=1), jnp.tile(b.start, (1, 1 + G1))
        next_in = jnp.concatenate([b.next_obs, jnp.zeros_like(copies)], axis=1)  # copies read no bootstrap
    else:
        obs_in, start_in, next_in = b.obs, b.start, b.next_obs
    q_in, q_next = agent_q(model, params["agent"], obs_in, start_in, next_in, fresh)
    q, q_next = q_in[:, :B], q_next[:, :B]
    _, tq_next = agent_q(model, target["agent"], b.obs, b.start, b.next_obs, fresh)
    take = lambda q, a: jnp.take_along_axis(q, a[..., None], axis=-1)[..., 0]  # noqa: E731
    q_tot = mixer.apply(params["mixer"], take(q, b.action), b.gstate)  # [L, B]
    a_star = jnp.argmax(q_next if cfg.double_q else tq_next, axis=-1)
    next_q_tot = mixer.apply(target["mixer"], take(tq_next, a_star), b.next_gstate)
    y = td_targets(b.reward.mean(-1), end, next_q_tot, cfg.gamma)
    mask = (jnp.arange(cfg.seq_len) >= cfg.burn_in).astype(jnp.float32)[:, None]
    td = jnp.sum(mask * w * jnp.square(q_tot - y)) / (mask.sum() * q_tot.shape[1])
    if consistent:
        rest = lambda x: x[1:]  # noqa: E731  the non-identity elements
        q_g = jnp.moveaxis(q_in[:, B:].reshape((cfg.seq_len, G1, B) + q_in.shape[2:]), 1, 0)  # [G-1, L, B, N, A]
        a_g = rest(P.augment_discrete_actions(group, b.action))
        q_tot_g = mixer.apply(params["mixer"], take(q_g, a_g), rest(P.augment_state(group, b.gstate)))
        # per element over the burn-in mask; the identity's term is zero (as in pse.element_mean)
        gap = mask * jnp.square(q_tot_g - q_tot[None]) / mask.mean()  # [G-1, L, B]
        gap = jnp.concatenate([jnp.zeros_like(gap[:1]), gap])
        consistency, weighted = P.element_mean(gap), P.element_mean(gap, weight)
    else:
        consistency = weighted = jnp.zeros(())
    stats = {"td_loss": td, "consistency": consistency, "q_tot": q_tot.mean(), "target": y.mean()}
    return td + weighted, stats


def make_algorithm(cfg: QMIXConfig, env: Environment) -> Algorithm:
    if not isinstance(env.action_space, Discrete):
        raise ConfigError("QMIX needs discrete actions: wrap a continuous env in envs.discretised.Discretised")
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
        loss=functools.partial(qmix_loss, model=QMIXModel(qnet, mixer, group, n, n_act, env.max_steps), cfg=cfg),
        seq_len=cfg.seq_len,
        discrete=True,
    )


def make_learner(cfg: QMIXConfig, env: Environment, env_params=None):
    """The QMIX learner; a continuous-action env is seen through ``Discretised`` (``action_step``)."""
    if isinstance(env.action_space, Box):
        env = Discretised(env, cfg.action_step)
    return make_offpolicy_learner(cfg, env, env_params, make_algorithm(cfg, env))
