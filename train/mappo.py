"""MAPPO with parameter sharing and a centralised critic, with PSE fused into the update.

``make_learner(cfg, env)`` gives a ``train.learner.Learner``: ``init(key) -> LearnerState`` and
``update(state, step=None) -> (state, metrics)``, one rollout of ``num_envs x rollout_len`` steps,
GAE, and ``update_epochs x num_minibatches`` gradient steps, all one jittable function.

PSE (``cfg.pse``). Every minibatch holds whole real samples; with ``da`` or ``pse`` it is
augmented inside the update by every group element with one ``einsum`` (observations, global
states) and a gather (actions), giving ``|G|`` times the data. The PPO ratio of a transformed
sample is supplement eq. 5's, ``pi(K_g a | L_g o) / pi_old(a | o)`` (``pse.ratio=behaviour``): the
virtual sample was drawn from ``K_g pi_old(.|o)``, so that is its importance weight;
``pse.ratio=transformed`` is the ablation ``pi(K_g a | L_g o) / pi_old(K_g a | L_g o)``, whose
denominator needs the behaviour policy run on every transformed observation stream during the
rollout. ``da`` is augmentation alone; ``pse`` adds the consistency loss of ``pse_jax.pse``, which
keeps ``pi(K_g a | L_g o)`` near ``pi(a | o)`` and so eq. 5's ratio near the real one.
A GRU policy tracks the ``|G|`` transformed streams in the rollout under either ratio: a
transformed history has its own recurrent state. Each element ``g`` has its own weight of
augmented samples and of consistency (``PSEConfig.element_weights``): all equal for a fixed
weight, each following its own measured breaking for ``pse.weight=adaptive``.

Discrete actions use a categorical policy, continuous ones a Gaussian with a learned
state-independent log-std, sampled unclipped and clipped to the action box for the env
(``train.policies``); ``K_g`` acts on them by permutation or by matrix.

Defaults follow supplement Table 1 (GAE 0.95, gamma 0.99, Huber delta 10, clip-norm 10, Adam eps
1e-5, orthogonal init, value and feature normalisation, recurrent chunks of 10). Actor and critic
are optimised by one Adam on the summed loss with one global gradient clip (Yu et al. use two
optimisers; with equal learning rates the difference is the shared clip only).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct
from flax.training.train_state import TrainState

from envs.core import AutoReset, Environment
from envs.rollout import EnvCarry, episode_metrics, reset_envs, rollout
from pse_jax import pse as P
from pse_jax.errors import ConfigError
from pse_jax.mpn import (
    MPNActor,
    MPNCritic,
    equivariant_error,
    free_path_norm,
    graph_error,
    graph_reps,
)
from pse_jax.nets import Actor, Critic
from pse_jax.symmetry import Group
from train import adaptive
from train.common import RolloutBudget, ValueNorm, gae
from train.learner import Learner
from train.policies import Distribution, distribution


def ppo_ratio(logp: jax.Array, behaviour_logp: jax.Array, transformed: bool) -> jax.Array:
    """PPO importance ratios ``[G, L, B]`` of a sample's ``G`` images ``(L_g o, K_g a)``.

    ``logp [G, L, B]``: ``log pi(K_g a | L_g o)`` under the policy being optimised (element 0 the
    identity). ``behaviour_logp [S, L, B]``: the rollout's behaviour log-probs, stream 0
    ``log pi_old(a | o)`` and, when the rollout tracked transformed streams (``S = G``), stream
    ``g`` ``log pi_old(K_g a | L_g o)``. Eq. 5 (``transformed=False``) divides every image by
    ``pi_old(a | o)``, the probability with which the virtual sample was drawn; the ablation
    (``transformed=True``, needs ``S = G``) divides image ``g`` by ``pi_old(K_g a | L_g o)``.
    """
    if transformed:
        if behaviour_logp.shape[0] != logp.shape[0]:
            raise ValueError(
                f"the transformed ratio needs {logp.shape[0]} behaviour streams, got "
                f"{behaviour_logp.shape[0]}"
            )
        return jnp.exp(logp - behaviour_logp)
    return jnp.exp(logp - behaviour_logp[:1])


class PPOBatch(NamedTuple):
    """Real samples of one update as sequences of ``L`` steps of one env (``L = 1``
    feed-forward): ``B = T / L * E`` sequences, each with its ``N`` agents; ``S`` behaviour
    streams. Minibatches are drawn along ``B``, so an env step's agents stay together and the
    critic reads its global state once (``nets.Critic``)."""

    obs: jax.Array  # [L, B, N, d_obs]
    gstate: jax.Array  # [L, B, d_s]
    action: jax.Array  # [L, B, N] int or [L, B, N, d_act] (continuous: the unclipped sample)
    logp: jax.Array  # [S, L, B, N] behaviour log-probs (see ``ppo_ratio``)
    adv: jax.Array  # [L, B, N]
    ret: jax.Array  # [L, B, N] value targets (not normalised)
    start: jax.Array  # [L, B] an episode starts at this step
    hidden: jax.Array  # [S, B, N, h] recurrent state at each sequence start
    # a GRU under ``pse.images=K``: the element of each tracked image stream at each step and the
    # probability it was drawn with ([K, L, B]; K = 0 otherwise, see ``make_learner``)
    element: jax.Array
    element_q: jax.Array

    # the axis of the B sequences in each field (minibatches are drawn along it)
    SEQ_AXIS = {"logp": 2, "hidden": 1, "element": 2, "element_q": 2}


# how PSE moves a minibatch (``pse.augment``): the behaviour log-probs, recurrent states and the
# streams' elements keep their own stream axis; advantages, targets and starts are invariant
PPO_ROLES = {
    "obs": P.OBS,
    "gstate": P.STATE,
    "action": P.ACTION,
    "logp": P.KEEP,
    "hidden": P.KEEP,
    "element": P.KEEP,
    "element_q": P.KEEP,
}


NETWORKS = ("mlp", "mpn", "eqmpn", "rpp")
GRAPH_NETWORKS = ("mpn", "eqmpn", "rpp")  # over the agent graph (pse_jax.mpn)
EQUIVARIANT_NETWORKS = ("eqmpn", "rpp")  # built from the group's equivariant layers


@dataclasses.dataclass(frozen=True)
class MAPPOConfig(RolloutBudget):
    total_steps: int = 200_000  # env steps per seed (one env step moves every agent)
    num_envs: int = 16  # parallel envs per seed
    rollout_len: int = 100  # env steps per env between updates
    update_epochs: int = 4  # passes over each rollout
    num_minibatches: int = 2  # minibatches per pass
    lr: float = 7e-4  # Adam learning rate of actor and critic
    anneal_lr: bool = False  # decay the learning rate linearly to 0 over training
    gamma: float = 0.99  # discount
    gae_lambda: float = 0.95  # GAE lambda
    clip_eps: float = 0.2  # PPO ratio clip (policy and value)
    ent_coef: float = 0.01  # entropy bonus weight
    vf_coef: float = 1.0  # value loss weight
    max_grad_norm: float = 10.0  # global gradient-norm clip
    huber_delta: float = 10.0  # Huber loss threshold of the value loss
    adam_eps: float = 1e-5  # Adam epsilon
    hidden: tuple = (64, 64)  # hidden layer widths of actor and critic
    activation: str = "relu"  # relu | tanh
    feature_norm: bool = True  # layer norm of the networks' inputs
    value_norm: bool = True  # normalise value targets by running statistics (PopArt-style)
    recurrent: bool = False  # a GRU actor and critic instead of feed-forward ones
    gru_features: int = 64  # recurrent: GRU width
    chunk_len: int = 10  # recurrent: sequence length trained through (divides rollout_len)
    init_log_std: float = -0.5  # continuous actions: initial log-std of the Gaussian policy
    # mlp | mpn (message passing over the agent graph) | eqmpn (equivariant MPN) | rpp (EQ-MPN
    # plus a penalised unconstrained path: approximately equivariant), pse_jax.mpn
    network: str = "mlp"
    mpn_rounds: int = 2  # network=mpn|eqmpn|rpp: rounds of message passing
    # network=rpp: lambda of the penalty lambda ||B||^2 on the unconstrained path B (0: free;
    # large: EQ-MPN), docs/design.md §18
    rpp_penalty: float = 0.1
    pse: P.PSEConfig = P.PSEConfig()

    def __post_init__(self):
        self.check_ranges()
        if self.recurrent and self.rollout_len % self.chunk_len:
            raise ConfigError(
                f"rollout_len ({self.rollout_len}) must be a multiple of chunk_len "
                f"({self.chunk_len})"
            )
        if self.activation not in ("relu", "tanh"):
            raise ConfigError(f"unknown activation {self.activation!r}: choose relu or tanh")
        if self.network not in NETWORKS:
            raise ConfigError(
                f"unknown network {self.network!r}: choose one of {', '.join(NETWORKS)}"
            )
        if self.network != "mlp" and (self.recurrent or not self.hidden):
            raise ConfigError(
                f"network={self.network} is feed-forward (recurrent=false), with hidden layers"
            )
        sequences = self.rollout_len // self.seq_len * self.num_envs
        if self.num_minibatches > sequences:
            what = (
                "num_envs x rollout_len / chunk_len" if self.recurrent else "num_envs x rollout_len"
            )
            raise ConfigError(
                f"num_minibatches ({self.num_minibatches}) exceeds the {sequences} env sequences "
                f"of an update ({what})"
            )

    @property
    def seq_len(self) -> int:
        return self.chunk_len if self.recurrent else 1


class PPOModel(NamedTuple):
    """The static parts ``ppo_loss`` applies: the networks, the action distribution, the env's
    group, whether it augments each minibatch (``pse=da|pse`` with more than one element) and
    whether the images are drawn per sample (``pse.images=K``) rather than every element's."""

    actor: Actor
    critic: Critic
    dist: Distribution
    group: Group
    augments: bool
    n_agents: int
    sampled: bool = False


def free_scale(penalty: float) -> float:
    """``s = 1 / sqrt(1 + lambda)``: the scale of ``alg.network=rpp``'s unconstrained path."""
    return 1.0 / math.sqrt(1.0 + penalty)


def rpp_penalty(params, penalty: float) -> jax.Array:
    """``lambda ||B||^2`` of the unconstrained path ``B = s U`` of every layer of ``params``
    (``pse_jax.mpn.RPPDense``): ``lambda s^2 ||U||^2``, a scalar."""
    return penalty * free_scale(penalty) ** 2 * free_path_norm(params)


def ppo_loss(
    params, vnorm: ValueNorm, mb: PPOBatch, images: P.Images, model: PPOModel, cfg: MAPPOConfig
):
    """The MAPPO loss of one minibatch of real samples, augmented here to ``[I, L, B, ...]``:
    the clipped surrogate with eq. 5's ratio (``ppo_ratio``), the entropy bonus, the Huber value
    loss on normalised targets and, for ``pse=pse``, the policy and value consistency terms.

    ``images`` (``pse.Images``, ``[I, L, B]``) says which element makes each image of each sample
    and how much each image weighs in each term: every element once (``pse.all_images``, then
    the images are one stacked ``pse.augment``) or the real sample and ``K`` drawn ones
    (``pse.sample_images``, moved per sample by ``pse.augment_each``), whose weighted sum is an
    unbiased estimate of the all-element loss. Returns ``(loss, stats)``."""
    pcfg, group, dist, n = cfg.pse, model.group, model.dist, model.n_agents
    if model.sampled:
        aug = P.augment_each(group, mb, PPO_ROLES, images.element)
    else:
        aug = P.augment(group if model.augments else None, mb, PPO_ROLES)
    obs, gstate, action, adv = aug.obs, aug.gstate, aug.action, aug.adv
    target = vnorm.normalize(aug.ret)
    n_images, L, B = obs.shape[0], obs.shape[1], obs.shape[2]
    rows = n_images * B * n  # the actor's batch: every image of every agent of every sequence
    _, logits = model.actor.apply(
        params["actor"],
        mb.hidden.reshape(rows, -1)
        if mb.hidden.shape[0] == n_images
        else jnp.tile(mb.hidden[0].reshape(B * n, -1), (n_images, 1)),
        jnp.moveaxis(obs, 0, 1).reshape(L, rows, -1),
        jnp.broadcast_to(mb.start[:, None, :, None], (L, n_images, B, n)).reshape(L, rows),
    )
    logits = jnp.moveaxis(logits.reshape(L, n_images, B, n, dist.size), 1, 0)  # [I, L, B, N, A]
    log_std = params.get("log_std")
    logp = dist.log_prob(logits, log_std, action)
    ratio = ppo_ratio(logp, mb.logp, pcfg.transformed_ratio)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -P.image_sum(
        images.data,
        jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv),
    )
    entropy = P.image_sum(images.entropy, dist.entropy(logits, log_std))
    v = model.critic.apply(params["critic"], gstate)  # [I, L, B, N]
    v_loss = P.image_sum(images.data, optax.huber_loss(v, target, delta=cfg.huber_delta))
    if pcfg.mode == "pse":
        element = images.element if model.sampled else None
        gap_pi = dist.consistency_gap(group, element, logits, log_std)  # [I, L, B, N]
        gap_v = jnp.square(v - v[None, 0])
        # unweighted (the mean over the elements used), for the logs
        cons_pi, cons_v = P.image_sum(images.entropy, gap_pi), P.image_sum(images.entropy, gap_v)
        cons_loss = P.image_sum(images.consistency, gap_pi + pcfg.value_weight * gap_v)
    else:
        cons_pi = cons_v = cons_loss = jnp.zeros(())
    consistency = cons_pi + pcfg.value_weight * cons_v
    total = pg - cfg.ent_coef * entropy + cfg.vf_coef * v_loss + cons_loss
    if cfg.network == "rpp":
        total = total + rpp_penalty(params, cfg.rpp_penalty)
    stats = {
        "pg_loss": pg,
        "value_loss": v_loss,
        "entropy": entropy,
        "consistency": consistency,
        "policy_consistency": cons_pi,
        "value_consistency": cons_v,
        "approx_kl": ((ratio - 1) - jnp.log(ratio)).mean(),
        "clip_frac": (jnp.abs(ratio - 1) > cfg.clip_eps).mean(),
    }
    return total, stats


@struct.dataclass
class LearnerState:
    train: TrainState  # params {"actor", "critic"} and the optimiser
    value_norm: ValueNorm
    envs: EnvCarry  # env states, current observations, episode starts
    hidden: (
        jax.Array
    )  # [S, E, N, h]: S = |G| behaviour streams when tracked (see `streams`), else 1
    key: jax.Array
    update: jax.Array  # int32 number of updates done
    env_params: Any
    trust: jax.Array  # [G] adaptive PSE: measured trust per group element in [0, 1] (1 otherwise)
    breaking: (
        jax.Array
    )  # [G, 4] adaptive PSE: last measured (eps, delta, mmd2, mmd2_se) per element
    # a GRU under pse.images=K: each env's K image streams, their elements and the probability each
    # was drawn with (``StreamPlan``); None otherwise (so older checkpoints keep their layout)
    plan: Any = None
    # pse.trust=local: the last measurement state by state (``adaptive.Local``); None otherwise
    local: Any = None


@struct.dataclass
class StreamPlan:
    """The elements of a GRU's tracked image streams under ``pse.images=K``: one per stream and env,
    drawn in proportion to the shares when the env's episode starts (``draw_streams``) and kept
    for the episode, so each stream's recurrent state is that of one transformed history."""

    element: jax.Array  # [K, E] int32
    q: jax.Array  # [K, E] the probability the element had when it was drawn


def draw_streams(key, plan: StreamPlan, share, starts) -> StreamPlan:
    """Redraw the elements of the envs whose episode starts (``starts [E]``) from the current
    ``share [G]`` (``pse.draw_probabilities``); the other envs keep theirs."""
    q = P.draw_probabilities(share)
    logits = jnp.where(q > 0, jnp.log(jnp.maximum(q, 1e-30)), -jnp.inf)
    new = jax.random.categorical(key, logits, shape=plan.element.shape).astype(jnp.int32)
    return StreamPlan(
        element=jnp.where(starts[None], new, plan.element),
        q=jnp.where(starts[None], q[new], plan.q),
    )


def check_env(cfg: MAPPOConfig, env: Environment) -> None:
    """Refuse a config the env cannot serve (checked when a run's config is built)."""
    if cfg.network == "mlp":
        return
    if (why := graph_error(env)) is not None:
        raise ConfigError(
            f"alg.network={cfg.network} needs the agent graph (env=wildlife env.obs=egocentric): "
            f"{why}"
        )
    if (
        cfg.network in EQUIVARIANT_NETWORKS
        and (why := equivariant_error(env.group(cfg.pse.group), cfg.hidden)) is not None
    ):
        raise ConfigError(f"alg.network={cfg.network} cannot be built for this env's group: {why}")


def make_learner(cfg: MAPPOConfig, env: Environment, env_params=None) -> Learner:
    pcfg = cfg.pse
    group = env.group(pcfg.group)
    G = group.size if pcfg.augments else 1
    sampled = pcfg.sampled and G > 1
    K = pcfg.num_images(group.size) if G > 1 else 0  # images per real sample besides it
    # behaviour streams tracked in the rollout: for the transformed ratio's denominator, or the
    # recurrent states of the transformed histories (every element's, or the K drawn ones')
    tracked = pcfg.augments and (pcfg.transformed_ratio or cfg.recurrent) and G > 1
    planned = tracked and sampled  # a GRU under pse.images=K: K streams of drawn elements
    local = pcfg.adaptive and pcfg.trust == "local" and G > 1  # a trust per element and sample
    streams = (1 + K if planned else group.size) if tracked else 1
    n = env.n_agents
    dist = distribution(env.action_space)
    n_act = dist.size
    wrapped = AutoReset(env)
    env_params = env.default_params() if env_params is None else env_params
    check_env(cfg, env)
    if cfg.network in GRAPH_NETWORKS:
        eq = cfg.network in EQUIVARIANT_NETWORKS
        policy, value = (
            (graph_reps(group, n, "policy"), graph_reps(group, n, "value")) if eq else (None, None)
        )
        free = free_scale(cfg.rpp_penalty) if cfg.network == "rpp" else None
        actor = MPNActor(
            n, n_act, cfg.hidden, cfg.mpn_rounds, cfg.activation, cfg.feature_norm, policy, free
        )
        critic = MPNCritic(
            n, cfg.hidden, cfg.mpn_rounds, cfg.activation, cfg.feature_norm, value, free
        )
    else:
        actor = Actor(
            n_act, cfg.hidden, cfg.activation, cfg.feature_norm, cfg.recurrent, cfg.gru_features
        )
        critic = Critic(n, cfg.hidden, cfg.activation, cfg.feature_norm)
    E, T, L = cfg.num_envs, cfg.rollout_len, cfg.seq_len
    model = PPOModel(
        actor=actor,
        critic=critic,
        dist=dist,
        group=group,
        augments=G > 1,
        n_agents=n,
        sampled=sampled,
    )

    def lr_schedule(count):
        if not cfg.anneal_lr:
            return cfg.lr
        per_update = cfg.update_epochs * cfg.num_minibatches
        return cfg.lr * (1.0 - jnp.minimum(count // per_update, cfg.num_updates) / cfg.num_updates)

    tx = optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr_schedule, eps=cfg.adam_eps)
    )

    def init(key) -> LearnerState:
        k_actor, k_critic, k_env, _, key = jax.random.split(
            key, 5
        )  # (5: every seed draws as before)
        h0 = actor.initial_hidden((1, E * n))
        actor_params = actor.init(
            k_actor, h0[0], jnp.zeros((1, E * n, env.obs_dim)), jnp.zeros((1, E * n), bool)
        )
        critic_params = critic.init(k_critic, jnp.zeros((1, env.state_dim)))
        params = {"actor": actor_params, "critic": critic_params}
        if not dist.discrete:  # state-independent log-std of the Gaussian policy
            params["log_std"] = jnp.full((n_act,), cfg.init_log_std, jnp.float32)
        train = TrainState.create(apply_fn=None, params=params, tx=tx)
        trust, breaking = adaptive.initial(group)  # adaptive: measured in the first update
        return LearnerState(
            train=train,
            value_norm=ValueNorm.create(),
            envs=reset_envs(wrapped, k_env, env_params, E),
            hidden=actor.initial_hidden((streams, E, n)),
            key=key,
            update=jnp.zeros((), jnp.int32),
            env_params=env_params,
            trust=trust,
            breaking=breaking,
            plan=StreamPlan(element=jnp.ones((K, E), jnp.int32), q=jnp.ones((K, E)))
            if planned
            else None,
            local=adaptive.initial_local(group, pcfg.measure_samples, env.state_dim)
            if local
            else None,
        )

    # ------------------------------------------------------------------ rollout
    def behaviour(params, share):
        """The rollout policy; with ``pse`` it also runs on every transformed observation stream
        (a GRU under ``pse.images=K``: on its K drawn streams, ``StreamPlan``)."""

        def policy(carry, key, obs, starts):
            if planned:
                (hidden_in, plan), (key, k_draw) = carry, jax.random.split(key)
                plan = draw_streams(k_draw, plan, share, starts)
                obs_streams = jnp.concatenate(
                    [obs[None], P.transform_each(group.obs, plan.element, obs)]
                )
            else:
                hidden_in = carry
                obs_streams = (
                    P.augment_obs(group, obs) if streams > 1 else obs[None]
                )  # [S, E, N, d]
            resets = jnp.broadcast_to(starts[None, :, None], (streams, E, n))
            hidden, logits = actor.apply(
                params["actor"],
                hidden_in.reshape(streams * E * n, -1),
                obs_streams.reshape(1, streams * E * n, -1),
                resets.reshape(1, -1),
            )
            logits = logits.reshape(streams, E, n, n_act)
            log_std = params.get("log_std")
            action = dist.sample(key, logits[0], log_std)  # stream 0 is the identity element
            if planned:  # eq. 5's ratio only needs the real stream's log-prob
                logp = dist.log_prob(logits[:1], log_std, action[None])
                extra = {
                    "logp": logp,
                    "hidden": hidden_in,
                    "action": action,
                    "element": plan.element,
                    "q": plan.q,
                }
                return (hidden.reshape(streams, E, n, -1), plan), dist.env_action(action), extra
            stream_actions = (
                P.augment_actions(group, action)[:streams] if streams > 1 else action[None]
            )
            logp = dist.log_prob(logits, log_std, stream_actions)
            extra = {"logp": logp, "hidden": hidden_in, "action": action}
            return hidden.reshape(streams, E, n, -1), dist.env_action(action), extra

        return policy

    # ------------------------------------------------------------------ loss
    # ------------------------------------------------------------------ update
    no_plan = jnp.zeros(
        (0, L, T // L * E), jnp.int32
    )  # PPOBatch.element when no streams are planned

    def to_sequences(x, lead=0):
        """``[..., T, E, ...]`` (``lead`` axes before T) -> ``[..., L, T/L*E, ...]``."""
        shape = x.shape
        pre, rest = shape[:lead], shape[lead + 2 :]
        x = x.reshape(pre + (T // L, L, E) + rest)
        x = jnp.moveaxis(x, lead + 1, lead)  # [..., L, T/L, E, ...]
        return x.reshape(pre + (L, T // L * E) + rest)

    def images_of(coef: P.ElementWeights, share, weight, mb: PPOBatch, key) -> P.Images:
        """The images ``ppo_loss`` reads for minibatch ``mb`` (``pse.Images``)."""
        shape = mb.start.shape  # [L, B]
        if G == 1:  # no augmentation: the real samples alone
            return P.all_images(P.element_coefficients(share[..., :1], weight[..., :1]), shape)
        if planned:  # the GRU's tracked streams: their elements, weighted by how they were drawn
            return P.drawn_images(coef, mb.element, mb.element_q)
        if sampled:  # feed-forward: K elements drawn afresh per sample in every minibatch
            return P.sample_images(key, coef, share, K, shape)
        return P.all_images(coef, shape)

    def update(ls: LearnerState, step=None):
        """One update; ``step`` (optional) is ``ls.update`` known outside a vmap over seeds, so
        that the ``lax.cond`` of the adaptive remeasurement stays a branch instead of a select."""
        done = ls.update if step is None else step
        params = ls.train.params
        progress = ls.update.astype(jnp.float32) / cfg.num_updates
        # the named scopes label the compiled program's parts in a profile
        # (benchmarks/profile_update.py)
        with jax.named_scope("rollout"):
            carry = (ls.hidden, ls.plan) if planned else ls.hidden
            behaviour_share = pcfg.element_weights(progress, ls.trust)[
                1
            ]  # the trust of the last measurement
            envs, carry, key, traj = rollout(
                wrapped,
                ls.env_params,
                behaviour(params, behaviour_share),
                ls.envs,
                carry,
                ls.key,
                T,
                keep_states=pcfg.adaptive,
            )
        hidden, plan = carry if planned else (carry, ls.plan)
        ls = ls.replace(envs=envs, hidden=hidden, key=key, plan=plan)
        with jax.named_scope("gae"):
            value = ls.value_norm.denormalize(critic.apply(params["critic"], traj.gstate))
            boot = ls.value_norm.denormalize(critic.apply(params["critic"], traj.next_gstate))
            adv, ret = gae(
                traj.reward,
                value,
                boot,
                traj.terminated[..., None],
                traj.done[..., None],
                cfg.gamma,
                cfg.gae_lambda,
            )
        vnorm = ls.value_norm.update(ret) if cfg.value_norm else ls.value_norm
        data = PPOBatch(
            obs=to_sequences(traj.obs),
            gstate=to_sequences(traj.gstate),
            action=to_sequences(traj.extra["action"]),
            logp=to_sequences(jnp.moveaxis(traj.extra["logp"], 1, 0), lead=1),
            adv=to_sequences(adv),
            ret=to_sequences(ret),
            start=to_sequences(traj.start),
            hidden=to_sequences(jnp.moveaxis(traj.extra["hidden"], 1, 0), lead=1)[:, 0],
            element=to_sequences(jnp.moveaxis(traj.extra["element"], 1, 0), lead=1)
            if planned
            else no_plan,
            element_q=to_sequences(jnp.moveaxis(traj.extra["q"], 1, 0), lead=1)
            if planned
            else no_plan.astype(jnp.float32),
        )
        num_seqs = T // L * E
        mb_size = num_seqs // cfg.num_minibatches
        trust, breaking, local_breaking = ls.trust, ls.breaking, ls.local
        if pcfg.adaptive:  # re-measured on the states and actions of this rollout
            key, k_measure = jax.random.split(ls.key)
            with jax.named_scope("adaptive"):
                trust, breaking, local_breaking = adaptive.remeasure(
                    env,
                    group,
                    pcfg,
                    cfg.gamma,
                    k_measure,
                    ls.env_params,
                    done,
                    trust,
                    breaking,
                    traj.env_state,
                    traj.action,
                    ls.local,
                    traj.gstate.reshape(T, E, -1) if local else None,
                )
            ls = ls.replace(key=key)
        weight, share = pcfg.element_weights(progress, trust)
        coef = P.element_coefficients(share, weight)

        def epoch(carry, _):
            train, key = carry
            key, k_perm = jax.random.split(key)
            k_images = None
            if sampled and not planned:  # (split only here: the other modes draw as before)
                k_perm, k_images = jax.random.split(k_perm)

            def split(x, ax, perm):
                x = x if perm is None else jnp.take(x, perm, axis=ax)
                x = x.reshape(x.shape[:ax] + (cfg.num_minibatches, mb_size) + x.shape[ax + 1 :])
                return jnp.moveaxis(x, ax, 0)

            with jax.named_scope("shuffle"):
                # one minibatch of every sequence: its order cannot change the
                # mean loss, so no shuffle
                perm = None
                if cfg.num_minibatches > 1:
                    perm = jax.random.permutation(k_perm, num_seqs)[: mb_size * cfg.num_minibatches]
                mbs = PPOBatch(
                    **{
                        k: split(v, PPOBatch.SEQ_AXIS.get(k, 1), perm)
                        for k, v in data._asdict().items()
                    }
                )

            def minibatch(train, xs):
                mb, k = xs
                with jax.named_scope("loss"):
                    if local:  # every sample's own trust per element, from the states near it
                        trust_b = adaptive.local_trust(
                            local_breaking,
                            mb.gstate.reshape(mb.gstate.shape[:2] + (-1,)),
                            cfg.gamma,
                            pcfg.adaptive_scale,
                        )  # [L, B, G]
                        weight_b, share_b = pcfg.element_weights(progress, trust_b)
                        coef_b = P.element_coefficients(share_b, weight_b)
                        images = images_of(coef_b, share_b, weight_b, mb, k)
                    else:
                        images = images_of(coef, share, weight, mb, k)
                    grads, stats = jax.grad(ppo_loss, has_aux=True)(
                        train.params, vnorm, mb, images, model, cfg
                    )
                    if local:
                        for j, name in enumerate(group.names[1:], start=1):
                            stats[f"local_trust_{name}"] = trust_b[..., j].mean()
                with jax.named_scope("optimizer"):
                    stats["grad_norm"] = optax.tree_utils.tree_norm(grads)
                    return train.apply_gradients(grads=grads), stats

            mb_keys = (
                jnp.zeros((cfg.num_minibatches, 2), jnp.uint32)
                if k_images is None
                else jax.random.split(k_images, cfg.num_minibatches)
            )
            train, stats = jax.lax.scan(minibatch, train, (mbs, mb_keys))
            return (train, key), stats

        key, k_epochs = jax.random.split(ls.key)
        (train, _), stats = jax.lax.scan(epoch, (ls.train, k_epochs), None, cfg.update_epochs)
        ls = ls.replace(
            train=train,
            value_norm=vnorm,
            key=key,
            update=ls.update + 1,
            trust=trust,
            breaking=breaking,
            local=local_breaking,
        )
        metrics = {k: v.mean() for k, v in stats.items()}
        metrics.update(episode_metrics(traj.info, env.metric_names))
        metrics.update(adaptive.metrics(group, pcfg, trust, breaking, weight))
        metrics["update"] = ls.update
        metrics["env_steps"] = ls.update * cfg.steps_per_update
        return ls, metrics

    def greedy(ls: LearnerState):
        """The trained policy without exploration (most likely action, or the Gaussian mean) for
        one env, from a single seed's state."""
        params = ls.train.params

        def act(hidden, obs):
            hidden, out = actor.apply(params["actor"], hidden, obs[None], jnp.zeros((1, n), bool))
            return hidden, jnp.argmax(out[0], -1) if dist.discrete else dist.env_action(out[0])

        return actor.initial_hidden((n,)), act

    def explore(ls: LearnerState):
        """The trained policy as it acts in training (sampled) for one env, from a
        single seed's state."""
        params = ls.train.params

        def act(hidden, key, obs):
            hidden, out = actor.apply(params["actor"], hidden, obs[None], jnp.zeros((1, n), bool))
            return hidden, dist.env_action(dist.sample(key, out[0], params.get("log_std")))

        return actor.initial_hidden((n,)), act

    rows = (1 + K if sampled else G) * n * L * (T // L * E // cfg.num_minibatches)
    return Learner(
        init=init,
        update=update,
        cfg=cfg,
        env=env,
        greedy=greedy,
        batch_rows=rows,
        params=lambda ls: ls.train.params,
        explore=explore,
    )
