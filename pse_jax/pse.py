"""PSE pieces shared by every algorithm: augmentation, consistency losses, weight schedules.

Augmentation maps a batch by every group element at once (``einsum`` over the stacked matrices,
no Python loop over elements) and returns arrays with a new leading group axis ``[G, ...]``.

Consistency losses (DESIGN section 1, part 2):
  * policy: ``KL(K_g pi(.|s) || pi(.|L_g s))`` for categorical policies — the transformed
    policy of the original observation against the policy of the transformed observation. It is
    zero exactly when the policy is equivariant. Gradients flow through both terms, so the
    penalty pulls the two towards each other (the paper's main text, which would say which side
    is held fixed, is not available; this is our choice, see the README);
  * value: ``(V(s) - V(L_g s))^2`` (a value is invariant);
  * Q (supplement eq. 10): ``(Q(s, a) - Q(L_g s, K_g a))^2``.
Each is averaged over the batch and over the group elements given.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from pse_jax.symmetry import Group

# ----------------------------------------------------------------------------------------------
# Augmentation
# ----------------------------------------------------------------------------------------------


def transform(mats: jax.Array, x: jax.Array) -> jax.Array:
    """``[G, ...]``: every ``mats[g] @ x[..., :]`` for ``mats (G, d, d)`` and ``x [..., d]``."""
    return jnp.einsum("gij,...j->g...i", mats, x)


def augment_obs(group: Group, obs: jax.Array) -> jax.Array:
    return transform(group.obs, obs)


def augment_state(group: Group, state: jax.Array) -> jax.Array:
    return transform(group.state, state)


def augment_logits(group: Group, logits: jax.Array) -> jax.Array:
    """Logits of the transformed policy ``K_g pi``: ``(K_g pi)(K_g a) = pi(a)``."""
    return transform(group.action, logits)


def augment_discrete_actions(group: Group, actions: jax.Array) -> jax.Array:
    """``[G, ...]`` images of integer actions under every element (the permutation ``K_g``)."""
    return jnp.take(group.action_perm, actions, axis=1)


def augment_actions(group: Group, actions: jax.Array) -> jax.Array:
    """``[G, ...]`` images of actions: integer actions by the permutations, vectors by ``K_g``."""
    if jnp.issubdtype(actions.dtype, jnp.integer):
        return augment_discrete_actions(group, actions)
    return transform(group.action, actions)


def broadcast_group(group_size: int, x: jax.Array) -> jax.Array:
    """Repeat an invariant quantity (advantages, returns, masks) along a leading group axis."""
    return jnp.broadcast_to(x, (group_size,) + x.shape)


# ----------------------------------------------------------------------------------------------
# Consistency losses
# ----------------------------------------------------------------------------------------------


def categorical_kl(logits_p: jax.Array, logits_q: jax.Array) -> jax.Array:
    """``KL(p || q)`` over the last axis."""
    logp = jax.nn.log_softmax(logits_p)
    logq = jax.nn.log_softmax(logits_q)
    return jnp.sum(jnp.exp(logp) * (logp - logq), axis=-1)


def policy_consistency(group: Group, logits: jax.Array, logits_transformed: jax.Array) -> jax.Array:
    """Mean ``KL(K_g pi(.|s) || pi(.|L_g s))``.

    ``logits [..., n_act]`` on the original observations, ``logits_transformed [G, ..., n_act]`` on
    the transformed ones.
    """
    return categorical_kl(augment_logits(group, logits), logits_transformed).mean()


def value_consistency(values: jax.Array, values_transformed: jax.Array) -> jax.Array:
    """Mean ``(V(s) - V(L_g s))^2``; ``values [...]``, ``values_transformed [G, ...]``."""
    return jnp.square(values_transformed - values[None]).mean()


def q_consistency(q: jax.Array, q_transformed: jax.Array) -> jax.Array:
    """Supplement eq. 10: mean ``(Q(s, a) - Q(L_g s, K_g a))^2``; ``q [...]``, ``q_transformed [G, ...]``."""
    return jnp.square(q_transformed - q[None]).mean()


# ----------------------------------------------------------------------------------------------
# Weight schedule
# ----------------------------------------------------------------------------------------------

SCHEDULES = ("fixed", "linear", "cosine")


def consistency_weight(schedule: str, start: float, end: float, progress: jax.Array) -> jax.Array:
    """Weight of the consistency term at training ``progress`` in ``[0, 1]``.

    ``fixed`` keeps ``start``; ``linear`` and ``cosine`` anneal from ``start`` to ``end``.
    """
    progress = jnp.clip(progress, 0.0, 1.0)
    if schedule == "fixed":
        return jnp.asarray(start, jnp.float32)
    if schedule == "linear":
        return start + (end - start) * progress
    if schedule == "cosine":
        return end + 0.5 * (start - end) * (1.0 + jnp.cos(math.pi * progress))
    raise ValueError(f"unknown consistency schedule {schedule!r}: choose one of {', '.join(SCHEDULES)}")


# ----------------------------------------------------------------------------------------------
# Configuration shared by the algorithms
# ----------------------------------------------------------------------------------------------

MODES = ("none", "da", "pse")


@dataclasses.dataclass(frozen=True)
class PSEConfig:
    """How symmetry is exploited.

    ``mode``: ``none`` (plain), ``da`` (naive augmentation: transformed samples scored against
    the original behaviour probability, supplement eq. 5), ``pse`` (augmented samples with their
    own behaviour log-probs, plus the consistency loss). ``group``: the env's group by name
    (``None``: the env's default). ``weight``: the consistency weight — a number, annealed to
    ``weight_end`` by ``schedule`` — or ``"adaptive"`` (see ``adaptive_trust``): the weight and
    the share of augmented samples in the loss follow the measured symmetry breaking.
    ``value_weight``: relative weight of the value-invariance term.
    """

    mode: str = "pse"
    group: str | None = None
    weight: float | str = 0.1
    weight_end: float = 0.0
    schedule: str = "fixed"
    value_weight: float = 1.0
    adaptive_max: float = 0.1  # adaptive: the weight at full trust (no measured breaking)
    adaptive_scale: float = 1.0  # adaptive: relative breaking rho at which trust halves
    remeasure_every: int = 10  # adaptive: updates between measurements on the agent's own states
    measure_samples: int = 32  # adaptive: (s, a, g) triples per measurement, K = 16 next states

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown pse mode {self.mode!r}: choose one of {', '.join(MODES)}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown consistency schedule {self.schedule!r}: choose one of {', '.join(SCHEDULES)}")
        if isinstance(self.weight, str):
            if self.weight != "adaptive":
                raise ValueError(f"pse.weight must be a number >= 0 or 'adaptive', got {self.weight!r}")
            if self.mode != "pse":
                raise ValueError("pse.weight=adaptive needs pse=pse (the consistency loss)")
        elif self.weight < 0:
            raise ValueError("consistency weights must be >= 0")
        if self.weight_end < 0 or self.value_weight < 0 or self.adaptive_max < 0:
            raise ValueError("consistency weights must be >= 0")
        if self.adaptive_scale <= 0 or self.remeasure_every < 1 or self.measure_samples < 2:
            raise ValueError("adaptive_scale must be > 0, remeasure_every >= 1, measure_samples >= 2")

    @property
    def augments(self) -> bool:
        return self.mode in ("da", "pse")

    @property
    def adaptive(self) -> bool:
        return self.weight == "adaptive"

    def weight_at(self, progress, trust):
        """The consistency weight at training ``progress`` for the current ``trust`` in [0, 1].

        Fixed weights follow ``schedule``. Adaptive: ``adaptive_max * trust``, annealed to zero by
        ``schedule`` (cosine when ``schedule`` is ``fixed``): the symmetry prior helps most early,
        and late in training the policy should fit the dynamics it actually meets.
        """
        if not self.adaptive:
            return consistency_weight(self.schedule, self.weight, self.weight_end, progress)
        anneal = consistency_weight("cosine" if self.schedule == "fixed" else self.schedule, 1.0, 0.0, progress)
        return self.adaptive_max * trust * anneal


def adaptive_trust(eps, mmd2, mmd2_se, reward_scale, gamma: float, scale: float):
    """How much to trust the symmetry, in ``(0, 1]``, from measured breaking (Proposition 1).

    Proposition 1 bounds the value error of assuming symmetry by ``(eps + gamma delta)/(1-gamma)``,
    ``delta`` being a discrepancy of expected *values* of next states. Our ``delta`` is a kernel MMD
    of next states; a value function of range ``V ~ R/(1-gamma)`` changes its expectation by about
    ``V * MMD`` (for functions in the kernel's RKHS), so relative to the value scale ``V`` the
    bound reads ``rho = eps / R + gamma * delta / (1 - gamma)``, with ``R`` the scale of per-step
    rewards. The ``1/(1 - gamma)`` amplifies estimation noise a hundredfold, so only breaking that
    is statistically there counts: ``delta`` is the root of a 3-standard-error lower confidence
    bound of the mean MMD^2 (zero when that bound is negative; ``eps`` is already corrected for
    its noise floor). The trust is ``1 / (1 + rho / scale)``: 1 for an exact symmetry, 1/2 when
    the bound equals ``scale`` value ranges, and towards 0 as breaking compounds over the horizon.
    """
    delta_eff = jnp.sqrt(jnp.maximum(mmd2 - 3.0 * mmd2_se, 0.0))
    rho = jnp.maximum(eps, 0.0) / jnp.maximum(reward_scale, 1e-6) + gamma * delta_eff / (1.0 - gamma)
    return 1.0 / (1.0 + rho / scale)


def action_consistency(group: Group, actions: jax.Array, actions_transformed: jax.Array) -> jax.Array:
    """Deterministic or mean continuous actions: mean ``|K_g mu(s) - mu(L_g s)|^2``.

    ``actions [..., d_act]`` on the original observations, ``actions_transformed [G, ..., d_act]``.
    """
    return jnp.square(actions_transformed - transform(group.action, actions)).sum(-1).mean()
