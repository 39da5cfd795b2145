"""MADDPG (Lowe et al. 2017) with PSE: decentralised actors, a centralised
critic ``Q(s, a_1..a_N)``.

Parameter sharing for homogeneous agents: one actor over each agent's observation, one critic
``Q_i(s, a_1..a_N) = Q(s, a, onehot(i))`` trained on agent ``i``'s own reward. Discrete actions
are one-hot vectors: the rollout samples the actor's categorical, the losses use Gumbel-softmax
samples with the straight-through estimator; continuous actions are ``tanh`` outputs with
Gaussian exploration noise (``explore_std``) clipped to [-1, 1]. Targets use the target actor and
critic, ``y_i = r_i + gamma (1 - end) Q_i^-(s', mu^-(o'))`` (``end``: see
``offpolicy.episode_end``), both target networks following the online ones by Polyak averaging
(``tau``). Agent ``i``'s actor loss is ``-Q_i(s, a_1, .., mu(o_i), .., a_N)`` with the other agents'
actions from the buffer, plus a small penalty on the actor's raw outputs (``actor_reg``, as
in the original code).

PSE (``pse=pse``): the critic and the actor train on images of the replayed transitions too (made
when a batch is drawn, ``pse.replay=real``; or stored in the buffer, ``pse.replay=images``), and
the consistency terms are added over the drawn images (``pse.images``): supplement eq. 10 on the
critic, ``(Q(s, a) - Q(L_g s, K_g a))^2``, and, weighted by ``actor_consistency``, the actor term of
docs/design.md §2 — the KL between ``K_g pi(.|o)`` and ``pi(.|L_g o)`` for discrete actions,
``|K_g mu(o) - mu(L_g o)|^2`` for continuous ones. Both flow into both sides. ``pse=da``: the
images only. The actor term is off by default: the actor's gradient
through a straight-through sample of the critic is weak, so under Adam's normalised steps even a
small consistency gradient dominates it and the actor stops learning (docs/design.md §12).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from envs.core import Discrete, Environment
from pse_jax import pse as P
from pse_jax.nets import ActionCritic, Actor
from pse_jax.symmetry import Group
from train.common import gumbel_softmax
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
class MADDPGConfig(OffPolicyConfig):
    num_envs: int = 8
    rollout_len: int = 25
    buffer_size: int = 100_000
    batch_size: int = 256
    grad_steps: int = (
        8  # one gradient step per 25 env steps (2 left wildlife near random: docs/design.md §12)
    )
    learning_starts: int = 50
    lr: float = 1e-3  # critic
    actor_lr: float = 1e-3  # actor's Adam learning rate
    tau: float = 0.01
    hidden: tuple = (64, 64)
    gumbel_temperature: float = 1.0  # discrete actions: Gumbel-softmax temperature of the actor
    explore_std: float = 0.1  # continuous actions
    actor_reg: float = 1e-3  # weight of the actor's squared-logits (or actions) regulariser
    actor_consistency: float = (
        0.0  # pse=pse: weight of the actor's consistency term relative to the critic's
    )


class MADDPGModel(NamedTuple):
    """The static parts the MADDPG loss applies: actor, critic, group and action sizes."""

    actor: Actor
    critic: ActionCritic
    group: Group
    n_agents: int
    n_actions: int  # logits (discrete) or action dimensions
    discrete: bool


def actor_out(model: MADDPGModel, params, obs):
    """Actor outputs (logits, or pre-``tanh`` means) ``[..., N, A]`` of ``obs [..., N, d]``."""
    flat = obs.reshape(1, -1, obs.shape[-1])
    _, out = model.actor.apply(
        params, jnp.zeros((flat.shape[1], 1)), flat, jnp.zeros(flat.shape[:2], bool)
    )
    return out.reshape(obs.shape[:-1] + (model.n_actions,))


def act_vector(model: MADDPGModel, cfg: MADDPGConfig, key, out):
    """Differentiable actions from actor outputs: straight-through Gumbel one-hots or ``tanh``."""
    return gumbel_softmax(key, out, cfg.gumbel_temperature) if model.discrete else jnp.tanh(out)


def q_values(model: MADDPGModel, params, gstate, joint):
    """``Q_i(s, a)`` for every agent ``i``: ``gstate [..., d_s]``,
    ``joint [..., N, A]`` -> ``[..., N]``."""
    n, A = model.n_agents, model.n_actions
    lead = joint.shape[:-2]
    per_agent = lambda x: jnp.broadcast_to(x[..., None, :], lead + (n, x.shape[-1]))  # noqa: E731
    return model.critic.apply(
        params,
        per_agent(gstate),
        per_agent(joint.reshape(lead + (n * A,))),
        jnp.broadcast_to(jnp.eye(n, dtype=jnp.float32), lead + (n, n)),
    )


def maddpg_loss(params, target, batch, key, weight, share, model: MADDPGModel, cfg: MADDPGConfig):
    """Critic TD loss plus actor loss on a replay sample ``batch`` (``Transition`` s ``[B, 1,
    ...]``) and, for ``pse=pse``, the critic's ``Q`` consistency and (``actor_consistency``) the
    actor's, weighted by ``weight [G]``. The images (``offpolicy.loss_images``) are TD and actor
    rows too with ``pse.replay=real`` (each by its data weight); with ``pse.replay=images`` the
    sampled rows are, each weighted by its element's ``share [G]``. Returns ``(loss, stats)``."""
    group, n, A, discrete, pcfg = (
        model.group,
        model.n_agents,
        model.n_actions,
        model.discrete,
        cfg.pse,
    )
    pi = functools.partial(actor_out, model)
    q_of = functools.partial(q_values, model)
    b0 = jax.tree_util.tree_map(lambda x: x[:, 0], batch)  # sequences of one step
    B = b0.obs.shape[0]
    images = loss_images(pcfg, group, weight, share, key, B)
    n_images = 1 if images is None else images.element.shape[0]
    R = (
        n_images if images is not None and pcfg.replay == "real" else 1
    )  # image slots with TD and actor terms
    moved = (
        jax.tree_util.tree_map(lambda x: x[None], b0)
        if images is None
        else P.augment_each(group, b0, TRANSITION_ROLES, images.element)
    )  # [I, B, ...]
    b = jax.tree_util.tree_map(
        lambda x: x[:R].reshape((R * B,) + x.shape[2:]), moved
    )  # the TD rows
    w = td_weights(pcfg, images, share, b0.element)[:, None]  # [R B, 1]
    one_hot = lambda x: jax.nn.one_hot(x, A) if discrete else x  # noqa: E731
    a = one_hot(b.action)  # [R B, N, A]
    k_next, k_pi = jax.random.split(key)
    next_a = act_vector(model, cfg, k_next, pi(target["actor"], b.next_obs))
    end = episode_end(cfg, b).astype(jnp.float32)[:, None]
    y = b.reward + cfg.gamma * (1.0 - end) * q_of(target["critic"], b.next_gstate, next_a)
    q = q_of(params["critic"], b.gstate, a)
    critic_loss = (w * jnp.square(q - jax.lax.stop_gradient(y))).mean()
    # actor: agent i's action from the current policy, the others' from the buffer
    out = pi(params["actor"], b.obs)
    own = jnp.eye(n, dtype=bool)[None, :, :, None]  # [1, i, j, 1]
    joint = jnp.where(own, act_vector(model, cfg, k_pi, out)[:, None], a[:, None])  # [R B, i, N, A]
    q_pi = jax.vmap(lambda j: q_of(jax.lax.stop_gradient(params["critic"]), b.gstate, j), 1, 1)(
        joint
    )
    q_pi = jnp.diagonal(q_pi, axis1=1, axis2=2)  # Q_i with agent i's policy action: [R B, N]
    actor_loss = -(w * q_pi).mean() + cfg.actor_reg * jnp.square(out).mean()
    if pcfg.mode == "pse" and images is not None:
        if R == n_images:  # every image is a TD row already
            q_all, out_all = (
                q.reshape((n_images, B) + q.shape[1:]),
                out.reshape((n_images, B) + out.shape[1:]),
            )
        else:
            q_all = q_of(params["critic"], moved.gstate, one_hot(moved.action))  # [I, B, N]
            out_all = pi(params["actor"], moved.obs)  # [I, B, N, A]
        gap_q = jnp.square(q_all - q_all[:1])
        move = lambda x: P.transform_each(group.action, images.element, x)  # noqa: E731  K_g per image
        if discrete:
            gap_pi = P.categorical_kl(move(out_all[0]), out_all)
        else:
            gap_pi = jnp.square(jnp.tanh(out_all) - move(jnp.tanh(out_all[0]))).sum(-1)
        cons_q, cons_pi = P.image_sum(images.entropy, gap_q), P.image_sum(images.entropy, gap_pi)
        weighted = P.image_sum(images.consistency, gap_q + cfg.actor_consistency * gap_pi)
    else:
        cons_q = cons_pi = weighted = jnp.zeros(())
    consistency = cons_q + cfg.actor_consistency * cons_pi
    stats = {
        "critic_loss": critic_loss,
        "actor_loss": actor_loss,
        "q": q.mean(),
        "consistency": consistency,
        "q_consistency": cons_q,
        "policy_consistency": cons_pi,
    }
    return critic_loss + actor_loss + weighted, stats


def make_algorithm(cfg: MADDPGConfig, env: Environment) -> Algorithm:
    group = env.group(cfg.pse.group)
    discrete = isinstance(env.action_space, Discrete)
    n = env.n_agents
    A = env.action_space.n if discrete else env.action_space.shape[-1]
    actor = Actor(A, cfg.hidden, feature_norm=cfg.feature_norm)
    model = MADDPGModel(
        actor, ActionCritic(cfg.hidden, feature_norm=cfg.feature_norm), group, n, A, discrete
    )

    def init_params(key):
        k_a, k_c = jax.random.split(key)
        obs = jnp.zeros((1, n, env.obs_dim))
        return {
            "actor": model.actor.init(k_a, jnp.zeros((n, 1)), obs, jnp.zeros((1, n), bool)),
            "critic": model.critic.init(
                k_c, jnp.zeros((1, env.state_dim)), jnp.zeros((1, n * A)), jnp.zeros((1, n))
            ),
        }

    def sample(params, key, obs):
        out = actor_out(model, params["actor"], obs)
        if discrete:
            return jax.random.categorical(key, out).astype(jnp.int32)
        return jnp.clip(
            jnp.tanh(out) + cfg.explore_std * jax.random.normal(key, out.shape), -1.0, 1.0
        )

    def policy(params, progress):
        def act(carry, key, obs, starts):
            return carry, sample(params, key, obs), {}

        return act

    def explore(params):
        return jnp.zeros(()), lambda carry, key, obs: (carry, sample(params, key, obs))

    part = lambda name: optax.chain(  # noqa: E731
        optax.clip_by_global_norm(cfg.max_grad_norm),
        optax.adam(cfg.actor_lr if name == "actor" else cfg.lr, eps=cfg.adam_eps),
    )
    optimizer = optax.multi_transform(
        {"actor": part("actor"), "critic": part("critic")},
        lambda params: {k: jax.tree_util.tree_map(lambda _: k, v) for k, v in params.items()},
    )

    def greedy(params):
        def act(carry, obs):
            out = actor_out(model, params["actor"], obs)
            return carry, jnp.argmax(out, -1) if discrete else jnp.tanh(out)

        return jnp.zeros(()), act

    return Algorithm(
        init_params=init_params,
        init_carry=lambda: jnp.zeros(()),
        greedy=greedy,
        explore=explore,
        policy=policy,
        loss=functools.partial(maddpg_loss, model=model, cfg=cfg),
        seq_len=1,
        discrete=discrete,
        optimizer=optimizer,
    )


def make_learner(cfg: MADDPGConfig, env: Environment, env_params=None):
    return make_offpolicy_learner(cfg, env, env_params, make_algorithm(cfg, env))
