"""What QMIX and MADDPG share: the config fields, the learner state and the update loop.

One update (one jittable function): a rollout of ``num_envs x rollout_len`` steps with the
algorithm's exploring policy, its record added to the replay buffer (with its transformed copies
under ``pse=da|pse``), then ``grad_steps`` gradient steps, each on a fresh sample, each followed by
a target-network update (Polyak averaging with ``tau``, or a hard copy every ``target_period``
gradient steps). Gradient steps are skipped (``lax.cond``) until the buffer holds
``learning_starts`` steps per stream. An algorithm supplies an ``Algorithm``: its networks'
initialisation, the exploring policy, and its loss.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.core import AutoReset, Environment
from envs.rollout import EnvCarry, episode_metrics, reset_envs, rollout
from pse_jax import pse as P
from pse_jax.errors import ConfigError
from pse_jax.symmetry import Group
from train import adaptive, replay
from train.common import RolloutBudget
from train.learner import Learner


@dataclasses.dataclass(frozen=True)
class OffPolicyConfig(RolloutBudget):
    total_steps: int = 200_000  # env steps per seed
    num_envs: int = 8  # parallel envs per seed
    rollout_len: int = 25  # env steps per env between updates
    buffer_size: int = (
        50_000  # transitions (each holding every agent), the same with and without PSE
    )
    batch_size: int = 32  # sampled sequences (QMIX) or transitions (MADDPG) per gradient step
    grad_steps: int = 1  # gradient steps per update
    learning_starts: int = 100  # steps per buffer stream before the first gradient step
    lr: float = 5e-4  # Adam learning rate
    max_grad_norm: float = 10.0  # global gradient-norm clip
    adam_eps: float = 1e-5  # Adam epsilon
    gamma: float = 0.99  # discount
    tau: float = 0.005  # Polyak step of the target networks (used when target_period is 0)
    target_period: int = 0  # > 0: hard target copy every this many gradient steps instead
    hidden: tuple = (64, 64)  # hidden layer widths
    feature_norm: bool = True  # layer norm of the networks' inputs (observations, global states)
    bootstrap_truncated: bool = True  # bootstrap at the time limit (see ``episode_end``)
    pse: P.PSEConfig = P.PSEConfig()

    def __post_init__(self):
        self.check_ranges()
        if self.pse.trust == "local":
            raise ConfigError(
                "pse.trust=local is built for MAPPO (alg=mappo); QMIX and MADDPG trust each "
                "element globally (pse.trust=global)"
            )


class Algorithm(NamedTuple):
    """What is specific to an off-policy algorithm.

    ``init_params(key) -> params``; ``init_carry() -> carry`` of the rollout policy;
    ``policy(params, progress) -> rollout policy`` (see ``envs.rollout``), exploring according
    to training ``progress`` in [0, 1] and returning ``extra`` metrics (means are logged);
    ``loss(params, target_params, batch, key, weight, share) -> (loss, stats)`` on a sample of
    ``Transition`` s ``[B, seq_len, ...]``, with ``weight [G]`` the consistency weight and
    ``share [G]`` the weight of the TD (and actor) terms of each element's copies, looked up by
    ``Transition.element`` (``sample_weights``); ``seq_len``: sampled sequence length;
    ``discrete``: actions stored as integers; ``greedy(params) -> (carry, act)``: the policy
    without exploration for one env, ``act(carry, obs[N, d]) -> (carry, env actions)``;
    ``explore(params) -> (carry, act)``: the same as it explores at the end of training,
    ``act(carry, key, obs[N, d])``; ``optimizer``: optional ``optax`` transformation (default:
    clipped Adam with ``cfg.lr``).
    """

    init_params: Callable
    init_carry: Callable
    policy: Callable
    loss: Callable
    seq_len: int
    discrete: bool
    greedy: Callable
    explore: Callable
    optimizer: Any = None


@struct.dataclass
class OffPolicyState:
    params: Any
    target_params: Any
    opt_state: Any
    buffer: Any  # flashbax TrajectoryBufferState
    envs: EnvCarry
    carry: Any  # the rollout policy's recurrent state
    key: jax.Array
    update: jax.Array  # int32 updates done
    grad_steps: jax.Array  # int32 gradient steps taken
    env_params: Any
    trust: jax.Array  # [G] adaptive PSE: measured trust per group element (1 otherwise)
    breaking: (
        jax.Array
    )  # [G, 4] adaptive PSE: last measured (eps, delta, mmd2, mmd2_se) per element


def episode_end(cfg: OffPolicyConfig, batch):
    """Where a TD target stops bootstrapping: at true ends; at the time limit only when asked.

    By default a time limit bootstraps (``bootstrap_truncated``), the infinite-horizon
    convention MAPPO's GAE uses too. Every env's global state carries the normalised time, so a
    finite-horizon reading — nothing follows the last step — is defensible as well
    (``bootstrap_truncated=false``); it did worse in our runs (docs/design.md §12).
    """
    return batch.terminated if cfg.bootstrap_truncated else batch.done


def sample_weights(share: jax.Array, element: jax.Array) -> jax.Array:
    """Per-sample weights ``[B]`` of a replay sample, normalised to mean 1: ``share[element]``,
    the trust in the group element that made each copy (``element [B]``, 0 for real steps)."""
    w = share[element]
    return w / jnp.maximum(w.mean(), 1e-8)


def loss_images(
    pcfg: P.PSEConfig, group: Group, weight, share, key, batch_size: int
) -> P.Images | None:
    """The images of a replay sample's ``batch_size`` rows that a loss reads (``pse.Images``,
    ``[I, B]``, image 0 the rows themselves), or ``None`` when it reads none.

    ``pse.replay=real``: the buffer holds real transitions only, so under ``da`` and ``pse``
    every image the TD and actor terms see is made here, drawn per row in proportion to the
    shares (``pse.images=K``) or every element's (``all``), each weighted as in MAPPO
    (``pse.sample_images``). ``pse.replay=images``: the rows may be stored images already and
    the TD terms read them as they are; only ``pse``'s consistency term reads images made here.
    """
    needs = pcfg.augments and group.size > 1 and (pcfg.replay == "real" or pcfg.mode == "pse")
    if not needs:
        return None
    coef = P.element_coefficients(share, weight)
    if pcfg.sampled:
        return P.sample_images(
            jax.random.fold_in(key, 1), coef, share, pcfg.num_images(group.size), (batch_size,)
        )
    return P.all_images(coef, (batch_size,))


def td_weights(pcfg: P.PSEConfig, images: P.Images | None, share, element) -> jax.Array:
    """Per-row weights ``[R]`` of the TD (and actor) terms, mean 1 over a uniform sample: with
    ``pse.replay=real`` and images, the ``I B`` rows of the real samples and their images
    (image-major), each by its data weight; else the sampled rows, each by its element's share
    (``sample_weights``)."""
    if images is not None and pcfg.replay == "real":
        return (images.data * images.data.shape[0]).reshape(-1)
    return sample_weights(share, element)


def target_update(cfg: OffPolicyConfig, params, target, step):
    """Polyak averaging (``tau``), or a hard copy every ``target_period`` gradient steps."""
    if cfg.target_period > 0:
        return optax.periodic_update(params, target, step, cfg.target_period)
    return optax.incremental_update(params, target, cfg.tau)


def make_offpolicy_learner(
    cfg: OffPolicyConfig, env: Environment, env_params, alg: Algorithm
) -> Learner:
    pcfg = cfg.pse
    group = env.group(pcfg.group)
    wrapped = AutoReset(env)
    env_params = env.default_params() if env_params is None else env_params
    E, T = cfg.num_envs, cfg.rollout_len
    stored = (
        pcfg.augments and pcfg.replay == "images" and group.size > 1
    )  # every image in the buffer (supplement §6)
    rows = E * group.size if stored else E
    buffer = replay.make_buffer(cfg.buffer_size, rows, cfg.batch_size, alg.seq_len)
    if cfg.learning_starts * rows > cfg.buffer_size:
        raise ConfigError(
            f"learning_starts ({cfg.learning_starts} steps per stream) exceeds the buffer"
        )
    tx = alg.optimizer or optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr, eps=cfg.adam_eps)
    )
    ready_at = max(cfg.learning_starts, alg.seq_len)

    def init(key) -> OffPolicyState:
        k_params, k_env, _, key = jax.random.split(key, 4)  # (4: every seed draws as before)
        params = alg.init_params(k_params)
        trust, breaking = adaptive.initial(group)  # adaptive: measured in the first update
        return OffPolicyState(
            params=params,
            target_params=params,
            opt_state=tx.init(params),
            buffer=buffer.init(replay.example(env, alg.discrete)),
            envs=reset_envs(wrapped, k_env, env_params, E),
            carry=alg.init_carry(),
            key=key,
            update=jnp.zeros((), jnp.int32),
            grad_steps=jnp.zeros((), jnp.int32),
            env_params=env_params,
            trust=trust,
            breaking=breaking,
        )

    def gradient_step(carry, key, buffer_state, weight, share):
        params, target, opt_state, steps = carry
        k_sample, k_loss = jax.random.split(key)
        with jax.named_scope("sample"):
            batch = buffer.sample(buffer_state, k_sample).experience
        with jax.named_scope("loss"):
            grads, stats = jax.grad(alg.loss, has_aux=True)(
                params, target, batch, k_loss, weight, share
            )
        with jax.named_scope("optimizer"):
            stats["grad_norm"] = optax.tree_utils.tree_norm(grads)
            updates, opt_state = tx.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            steps = steps + 1
            target = target_update(cfg, params, target, steps)
        return (params, target, opt_state, steps), stats

    def update(ls: OffPolicyState, step=None):
        """One update; ``step`` (optional) is ``ls.update`` known outside a vmap over seeds, so
        that the ``lax.cond`` s (learning started, adaptive remeasurement) stay branches instead
        of selects that compute both sides."""
        done = ls.update if step is None else step
        progress = ls.update.astype(jnp.float32) / cfg.num_updates
        with jax.named_scope("rollout"):
            envs, carry, key, steps = rollout(
                wrapped,
                ls.env_params,
                alg.policy(ls.params, progress),
                ls.envs,
                ls.carry,
                ls.key,
                T,
                keep_states=pcfg.adaptive,
            )
        with jax.named_scope("replay"):
            buffer_state = replay.add_rollout(
                buffer, ls.buffer, replay.transitions(steps), group if stored else None
            )
        trust, breaking = ls.trust, ls.breaking
        if pcfg.adaptive:  # re-measured on the states and actions of this rollout
            key, k_measure = jax.random.split(key)
            with jax.named_scope("adaptive"):
                trust, breaking, _ = adaptive.remeasure(
                    env,
                    group,
                    pcfg,
                    cfg.gamma,
                    k_measure,
                    ls.env_params,
                    done,
                    trust,
                    breaking,
                    steps.env_state,
                    steps.action,
                )
        weight, share = pcfg.element_weights(progress, trust)
        if pcfg.mode != "pse":
            weight = jnp.zeros_like(weight)
        key, k_grad = jax.random.split(key)
        grad_keys = jax.random.split(k_grad, cfg.grad_steps)
        learn = (done + 1) * T >= ready_at

        def learn_all(
            c,
        ):  # the buffer is read, not carried: a carried buffer is copied every update
            return jax.lax.scan(
                lambda c, k: gradient_step(c, k, buffer_state, weight, share), c, grad_keys
            )

        c0 = (ls.params, ls.target_params, ls.opt_state, ls.grad_steps)
        stats_shape = jax.eval_shape(learn_all, c0)[1]
        (params, target, opt_state, n_grad), stats = jax.lax.cond(
            learn,
            learn_all,
            lambda c: (
                c,
                jax.tree_util.tree_map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), stats_shape),
            ),
            c0,
        )
        ls = ls.replace(
            params=params,
            target_params=target,
            opt_state=opt_state,
            buffer=buffer_state,
            envs=envs,
            carry=carry,
            key=key,
            update=ls.update + 1,
            grad_steps=n_grad,
            trust=trust,
            breaking=breaking,
        )
        metrics = {k: v.mean() for k, v in stats.items()}
        metrics.update({k: v.mean() for k, v in steps.extra.items()})
        metrics.update(episode_metrics(steps.info, env.metric_names))
        metrics.update(adaptive.metrics(group, pcfg, trust, breaking, weight))
        metrics["gradient_steps"] = n_grad
        metrics["update"] = ls.update
        metrics["env_steps"] = ls.update * cfg.steps_per_update
        return ls, metrics

    return Learner(
        init=init,
        update=update,
        cfg=cfg,
        env=env,
        greedy=lambda ls: alg.greedy(ls.params),
        params=lambda ls: ls.params,
        explore=lambda ls: alg.explore(ls.params),
    )
