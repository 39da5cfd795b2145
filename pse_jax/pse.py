"""PSE pieces shared by every algorithm: augmentation, consistency losses, weight schedules.

Augmentation maps a batch by every group element at once (``einsum`` over the stacked matrices,
no Python loop over elements) and returns arrays with a new leading group axis ``[G, ...]``. Where
every matrix is a signed permutation (the grid and 90-degree groups of the envs here), the same
product is a gather and a sign flip: ``O(d)`` per sample instead of ``O(d^2)``, with identical
results.

Consistency losses (``docs/design.md``, "The symmetry-consistency loss"):
  * policy: ``KL(K_g pi(.|s) || pi(.|L_g s))`` for categorical policies — the transformed
    policy of the original observation against the policy of the transformed observation. It is
    zero exactly when the policy is equivariant. Gradients flow through both terms, so the
    penalty pulls the two towards each other (the paper's main text, which would say which side
    is held fixed, is not available; this is our choice, docs/design.md §2);
  * value: ``(V(s) - V(L_g s))^2`` (a value is invariant);
  * Q (supplement eq. 10): ``(Q(s, a) - Q(L_g s, K_g a))^2``.
Each is averaged over the batch and over the group elements given.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pse_jax.errors import ConfigError
from pse_jax.symmetry import Group

# ----------------------------------------------------------------------------------------------
# Augmentation
# ----------------------------------------------------------------------------------------------


def signed_permutation(mats) -> tuple[np.ndarray, np.ndarray] | None:
    """``(source [G, d], sign [G, d])`` with ``mats[g] @ x == sign[g] * x[source[g]]`` when the
    matrices are known (not traced) and every row holds a single ``+-1``; else ``None``."""
    if isinstance(mats, jax.core.Tracer):
        return None
    m = np.asarray(mats)
    source = np.abs(m).argmax(axis=-1)
    sign = np.take_along_axis(m, source[..., None], axis=-1)[..., 0]
    rebuilt = np.zeros_like(m)
    np.put_along_axis(rebuilt, source[..., None], sign[..., None], axis=-1)
    if not (np.array_equal(rebuilt, m) and np.all(np.abs(sign) == 1)):
        return None
    return source.astype(np.int32), sign


def transform(mats: jax.Array, x: jax.Array) -> jax.Array:
    """``[G, ...]``: every ``mats[g] @ x[..., :]`` for ``mats (G, d, d)`` and ``x [..., d]``."""
    perm = signed_permutation(mats)
    if perm is None:
        return jnp.einsum("gij,...j->g...i", mats, x)
    source, sign = perm
    moved = jnp.take(x, source.reshape(-1), axis=-1).reshape(
        x.shape[:-1] + source.shape
    )  # [..., G, d]
    return jnp.moveaxis(moved * sign.astype(x.dtype), -2, 0)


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


SMALL_DIM = 8  # transform_each: vectors this short are moved by a matrix product


def transform_each(mats: jax.Array, element: jax.Array, x: jax.Array) -> jax.Array:
    """``[I, *b, *m, d]``: ``mats[element[i, *b]] @ x[*b, *m, :]``, one element per image and
    sample. ``element [I, *b]`` names an element for each of ``I`` images of every sample of the
    batch ``*b`` (the leading axes of ``x [*b, *m, d]``); axes ``*m`` (agents) share it.

    Signed permutations: every element's image by ``transform`` (one gather with a fixed index),
    then each sample's image picked whole (a gather of ``[*m, d]`` slices): on the CPU this is
    about half the time of gathering every entry by its own index. Other matrices, and vectors
    of at most ``SMALL_DIM`` entries (logits, actions: their gradient is then a product, not a
    scatter): one matrix-vector product per sample."""
    nb = element.ndim - 1  # batch axes
    if x.shape[-1] <= SMALL_DIM or signed_permutation(mats) is None:
        m = jnp.asarray(mats)[element]  # [I, *b, d, d]
        m = m.reshape(m.shape[:-2] + (1,) * (x.ndim - element.ndim) + m.shape[-2:])
        return jnp.einsum("...ij,...j->...i", m, x[None])
    b = x.shape[:nb]
    size = math.prod(b)
    every = transform(mats, x).reshape((mats.shape[0], size) + x.shape[nb:])  # [G, prod(b), *m, d]
    picked = every[element.reshape(element.shape[0], size), jnp.arange(size)[None]]
    return picked.reshape(element.shape + x.shape[nb:])


def actions_each(group: Group, element: jax.Array, actions: jax.Array) -> jax.Array:
    """``[I, *b, ...]`` images of actions, one element per image and sample (``transform_each``):
    integer actions ``[*b, N]`` by the permutations ``K_g``, vectors
    ``[*b, N, d]`` by the matrices."""
    if not jnp.issubdtype(actions.dtype, jnp.integer):
        return transform_each(group.action, element, actions)
    perm = group.action_perm[element]  # [I, *b, A]
    perm = perm.reshape(
        perm.shape[:-1] + (1,) * (actions.ndim - element.ndim + 1) + perm.shape[-1:]
    )
    shape = element.shape + actions.shape[element.ndim - 1 :]
    return jnp.take_along_axis(
        jnp.broadcast_to(perm, shape + perm.shape[-1:]), actions[None, ..., None], axis=-1
    )[..., 0]


def broadcast_group(group_size: int, x: jax.Array) -> jax.Array:
    """Repeat an invariant quantity (advantages, returns, masks) along a leading group axis."""
    return jnp.broadcast_to(x, (group_size,) + x.shape)


# How ``augment`` moves each field of a batch: observations by ``L_g``, global states by the state
# matrices, actions by ``K_g``, ``element`` becomes the index of the element that made the copy,
# ``keep`` fields stay as they are (no group axis); any other field is invariant and is repeated.
OBS, STATE, ACTION, ELEMENT, KEEP = "obs", "state", "action", "element", "keep"


def augment(group: Group | None, batch, roles: dict):
    """The batch (a ``NamedTuple``) moved by every element of ``group``: each field gains a
    leading group axis ``[G, ...]`` (element 0 the identity), moved according to ``roles``
    (field name -> ``OBS``, ``STATE``, ``ACTION``, ``ELEMENT`` or ``KEEP``; unnamed fields are
    invariant and repeated). ``group=None``: no augmentation, only the leading axis ``[1, ...]``.
    The one augmentation of PSE: MAPPO's minibatches and the off-policy replay records use it."""
    G = 1 if group is None else group.size

    def move(name, x):
        role = roles.get(name)
        if role == KEEP:
            return x
        if group is None:
            return x[None]
        if role == OBS:
            return augment_obs(group, x)
        if role == STATE:
            return augment_state(group, x)
        if role == ACTION:
            return augment_actions(group, x)
        if role == ELEMENT:
            return jnp.broadcast_to(
                jnp.arange(G, dtype=x.dtype).reshape((G,) + (1,) * x.ndim), (G,) + x.shape
            )
        return broadcast_group(G, x)

    return type(batch)(**{name: move(name, x) for name, x in batch._asdict().items()})


def augment_each(group: Group, batch, roles: dict, element: jax.Array):
    """``augment`` with one element per image and sample: ``element [I, *b]`` (``*b`` the leading
    batch axes every moved field shares) gives each field a leading image axis ``[I, *b, ...]``,
    image ``i`` of sample ``b`` moved by ``element[i, b]`` (``transform_each``)."""
    images = element.shape[0]

    def move(name, x):
        role = roles.get(name)
        if role == KEEP:
            return x
        if role == OBS:
            return transform_each(group.obs, element, x)
        if role == STATE:
            return transform_each(group.state, element, x)
        if role == ACTION:
            return actions_each(group, element, x)
        if role == ELEMENT:  # the element that made the image: g applied to a row made by h is g h
            g = element.reshape(element.shape + (1,) * (x.ndim - element.ndim + 1))
            return group.table[g, x[None]].astype(x.dtype)
        return broadcast_group(images, x)

    return type(batch)(**{name: move(name, x) for name, x in batch._asdict().items()})


# ----------------------------------------------------------------------------------------------
# Which images a loss sees, and how much each counts (docs/design.md, "Sampled images")
# ----------------------------------------------------------------------------------------------


class ElementWeights(NamedTuple):
    """Per-element coefficients ``[G]`` of the all-element loss of one real sample (element 0
    the identity): ``data`` of each element's image in the surrogate and the value loss (the
    shares, normalised to sum 1), ``entropy`` in the entropy bonus (uniform over the elements
    that are used), ``consistency`` in the consistency terms (the element's consistency weight
    over ``G``, as ``element_mean``). Under ``pse.trust=local`` every sample has its own:
    ``[*b, G]``."""

    data: jax.Array
    entropy: jax.Array
    consistency: jax.Array


class Images(NamedTuple):
    """The images of a batch that a loss reads: ``element [I, *b]`` (image 0 the real sample,
    element 0) and, per image and sample, the weight of its term in each part of the loss
    (``ElementWeights``'s fields, ``[I, *b]``). Summed over images, each weight is an unbiased
    estimate of the all-element coefficient sum; with every element once, it is that sum."""

    element: jax.Array
    data: jax.Array
    entropy: jax.Array
    consistency: jax.Array


def element_coefficients(share: jax.Array, weight: jax.Array) -> ElementWeights:
    """``ElementWeights`` from the shares ``[..., G]`` (identity 1; 0 for an element left out)
    and the consistency weights ``[..., G]`` of ``PSEConfig.element_weights``."""
    share = jnp.asarray(share, jnp.float32)
    used = (share > 0).astype(jnp.float32).at[..., 0].set(1.0)
    return ElementWeights(
        data=share / share.sum(-1, keepdims=True),
        entropy=used / used.sum(-1, keepdims=True),
        consistency=jnp.asarray(weight, jnp.float32) * used / share.shape[-1],
    )


def all_images(coef: ElementWeights, batch_shape: tuple) -> Images:
    """Every element once per sample (``pse.images=all``): ``[G, *batch_shape]``."""
    G = coef.data.shape[-1]
    batch_shape = tuple(batch_shape)
    spread = lambda c: jnp.moveaxis(jnp.broadcast_to(c, batch_shape + (G,)), -1, 0)  # noqa: E731
    return Images(
        jnp.broadcast_to(
            jnp.arange(G, dtype=jnp.int32).reshape((G,) + (1,) * len(batch_shape)),
            (G,) + batch_shape,
        ),
        *(spread(c) for c in coef),
    )


def draw_probabilities(share: jax.Array) -> jax.Array:
    """``q [..., G]``: the probability of drawing each non-identity element (``q[..., 0] = 0``),
    in proportion to its share; uniform when every share is 0 (then every image weighs 0)."""
    rest = jnp.asarray(share, jnp.float32).at[..., 0].set(0.0)
    total = rest.sum(-1, keepdims=True)
    G = rest.shape[-1]
    uniform = jnp.ones_like(rest).at[..., 0].set(0.0) / max(G - 1, 1)
    return jnp.where(total > 0, rest / jnp.maximum(total, 1e-30), uniform)


def pick(c: jax.Array, element: jax.Array) -> jax.Array:
    """``c[element]`` for per-element values ``c [G]``, or each sample's own for ``c [*b, G]``
    and ``element [K, *b]``: ``[K, *b]``."""
    if c.ndim == 1:
        return c[element]
    c = jnp.broadcast_to(c, element.shape[1:] + c.shape[-1:])
    return jnp.take_along_axis(c[None], element[..., None], axis=-1)[..., 0]


def drawn_images(coef: ElementWeights, element: jax.Array, q: jax.Array) -> Images:
    """The real sample plus ``K`` drawn images: ``element [K, *b]`` drawn with probabilities
    ``q [K, *b]`` (each the probability its element had when it was drawn). An image of element
    ``g`` weighs ``c_g / (K q)`` in each part of the loss, the importance weight that makes
    ``sum_images`` an unbiased estimate of the all-element loss (``c_0`` for the real sample).
    Coefficients ``[G]`` or per sample ``[*b, G]``."""
    K = element.shape[0]
    b = element.shape[1:]
    real = jnp.zeros((1,) + b, jnp.int32)
    scale = 1.0 / (K * jnp.maximum(q, 1e-30))

    def weights(c):
        return jnp.concatenate([jnp.broadcast_to(c[..., 0], (1,) + b), pick(c, element) * scale])

    return Images(jnp.concatenate([real, element.astype(jnp.int32)]), *(weights(c) for c in coef))


def sample_images(
    key: jax.Array, coef: ElementWeights, share: jax.Array, k: int, batch_shape: tuple
) -> Images:
    """``pse.images=k``: the real sample and ``k`` non-identity elements per sample, drawn with
    replacement in proportion to ``share`` (``draw_probabilities``; ``[G]``, or per sample
    ``[*batch_shape, G]``), ``[1 + k, *batch_shape]``."""
    q = draw_probabilities(share)
    logits = jnp.where(q > 0, jnp.log(jnp.maximum(q, 1e-30)), -jnp.inf)
    element = jax.random.categorical(key, logits, shape=(k,) + tuple(batch_shape)).astype(jnp.int32)
    return drawn_images(coef, element, pick(q, element))


def image_sum(weights: jax.Array, x: jax.Array) -> jax.Array:
    """``mean_b sum_i weights[i, b] x[i, b, ...]`` for ``weights [I, *b]`` and ``x [I, *b, ...]``
    (trailing axes of ``x``, such as agents, are averaged with the batch)."""
    w = weights.reshape(weights.shape + (1,) * (x.ndim - weights.ndim))
    return jnp.sum(w * x, axis=0).mean()


# ----------------------------------------------------------------------------------------------
# Consistency losses
# ----------------------------------------------------------------------------------------------


def categorical_kl(logits_p: jax.Array, logits_q: jax.Array) -> jax.Array:
    """``KL(p || q)`` over the last axis."""
    logp = jax.nn.log_softmax(logits_p)
    logq = jax.nn.log_softmax(logits_q)
    return jnp.sum(jnp.exp(logp) * (logp - logq), axis=-1)


def element_mean(x: jax.Array, weights: jax.Array | None = None) -> jax.Array:
    """Reduce a per-element term ``x [G, ...]`` to a scalar: the batch mean of each element,
    weighted by ``weights [G]`` (1 each when ``None``) and divided by ``G``.

    With unit weights this is the plain mean; a weight below 1 shrinks that element's pull
    without renormalising the others (a distrusted element adds less, it does not hand its
    share to the rest).
    """
    per = x.reshape(x.shape[0], -1).mean(axis=1)
    if weights is None:
        return per.mean()
    return jnp.sum(weights * per) / x.shape[0]


def policy_consistency(
    group: Group, logits: jax.Array, logits_transformed: jax.Array, weights=None
) -> jax.Array:
    """Mean ``KL(K_g pi(.|s) || pi(.|L_g s))``.

    ``logits [..., n_act]`` on the original observations, ``logits_transformed [G, ..., n_act]`` on
    the transformed ones; ``weights [G]`` per element (see ``element_mean``).
    """
    return element_mean(categorical_kl(augment_logits(group, logits), logits_transformed), weights)


def value_consistency(values: jax.Array, values_transformed: jax.Array, weights=None) -> jax.Array:
    """Mean ``(V(s) - V(L_g s))^2``; ``values [...]``, ``values_transformed [G, ...]``."""
    return element_mean(jnp.square(values_transformed - values[None]), weights)


def q_consistency(q: jax.Array, q_transformed: jax.Array, weights=None) -> jax.Array:
    """Supplement eq. 10: mean ``(Q(s, a) - Q(L_g s, K_g a))^2``; ``q [...]``,
    ``q_transformed [G, ...]``."""
    return element_mean(jnp.square(q_transformed - q[None]), weights)


def action_consistency(
    group: Group, actions: jax.Array, actions_transformed: jax.Array, weights=None
) -> jax.Array:
    """Deterministic or mean continuous actions: mean ``|K_g mu(s) - mu(L_g s)|^2``.

    ``actions [..., d_act]`` on the original observations, ``actions_transformed [G, ..., d_act]``.
    """
    gap = jnp.square(actions_transformed - transform(group.action, actions)).sum(-1)
    return element_mean(gap, weights)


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
    raise ConfigError(
        f"unknown consistency schedule {schedule!r}: choose one of {', '.join(SCHEDULES)}"
    )


# ----------------------------------------------------------------------------------------------
# Configuration shared by the algorithms
# ----------------------------------------------------------------------------------------------

MODES = ("none", "da", "pse")
RATIOS = ("behaviour", "transformed")
REPLAYS = ("real", "images")
TRUSTS = ("global", "local")


@dataclasses.dataclass(frozen=True)
class PSEConfig:
    """How symmetry is exploited.

    ``mode``: ``none`` (plain), ``da`` (augmented samples in the PPO / TD loss, no consistency
    term), ``pse`` (augmented samples plus the consistency loss: the supplement's PSE).
    ``ratio``: the PPO importance ratio of an augmented sample ``(L_g o, K_g a)``:
    ``behaviour`` is supplement eq. 5, ``pi(K_g a | L_g o) / pi_old(a | o)`` — the virtual
    sample was drawn from ``K_g pi_old(.|o)``, so this is its importance weight; ``transformed``
    is the ablation ``pi(K_g a | L_g o) / pi_old(K_g a | L_g o)``, numerator and denominator
    both on the transformed sample (supplement section 2 calls this "not the correct value").
    ``group``: the env's group by name (``None``: the env's default). ``weight``:
    ``"adaptive"`` (the default under ``pse``): every group element gets its own trust from its
    measured breaking (see ``adaptive_trust`` and ``element_weights``), used for its consistency
    term and for the share of its augmented samples; or a number, the supplement's fixed
    consistency weight (0.1 there), annealed to ``weight_end`` by ``schedule``. The default was
    chosen by measurement (docs/design.md §5). ``none`` and ``da`` have no consistency term:
    their ``weight`` defaults to 0, and ``"adaptive"`` there is refused. ``value_weight``:
    relative weight of the value-invariance term.

    ``images``: how many images of each real sample the loss reads (``da`` and ``pse``): ``K``
    elements drawn per sample in proportion to their share, importance-weighted so that the
    loss is an unbiased estimate of the all-element one (``sample_images``; docs/design.md,
    "Sampled images"), at the cost of ``K`` extra network passes whatever ``|G|``; ``all``
    every element once, the supplement's way. ``floor``: under the adaptive weight an element
    whose trust is below it gets share and weight 0, so it is never drawn and costs nothing.
    ``replay`` (QMIX, MADDPG): ``real`` keeps only real transitions in the buffer and makes
    images when a batch is drawn; ``images`` stores every element's copy (supplement §6).
    ``trust``: under the adaptive weight, ``global`` gives each element one trust; ``local``
    (MAPPO) one per element and sample, from the measured states near that sample
    (``train.adaptive.local_trust``; docs/design.md §19).
    """

    mode: str = "pse"  # none (plain) | da (images, no consistency term) | pse (images + term)
    group: str | None = None  # the env's group by name (null: the env's env.group)
    ratio: str = "behaviour"  # PPO ratio of an image: behaviour (supplement eq. 5) | transformed
    # adaptive (each element's trust from its measured breaking) | a number (the supplement's
    # fixed weight, 0.1) | null: the mode's default (adaptive under pse, 0 under none and da)
    weight: float | str | None = None
    weight_end: float = 0.0  # a fixed weight: its value at the end of training (see schedule)
    schedule: str = "fixed"  # a fixed weight: fixed | linear | cosine (to weight_end)
    value_weight: float = 1.0  # weight of the value-invariance term relative to the policy's
    adaptive_max: float = 0.1  # adaptive: the consistency weight of a fully trusted element
    adaptive_scale: float = 0.1  # adaptive: relative breaking rho at which trust halves
    # da|pse: images per real sample, drawn by share ("all": every element once)
    images: int | str = 1
    # adaptive: an element trusted below this is left out (never drawn, weight 0)
    floor: float = 0.05
    # QMIX/MADDPG: "real" transitions only (images made when sampled) or "images" stored
    replay: str = "real"
    # adaptive: one trust per element ("global") or per element and sample ("local", MAPPO)
    trust: str = "global"
    # adaptive: share of training over which an early full trust fades to the measured one
    fade: float = 0.0
    remeasure_every: int = 10  # adaptive: updates between measurements on the agent's own states
    # adaptive: (s, a) pairs per element and measurement, K = 16 next states
    measure_samples: int = 32

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"unknown pse mode {self.mode!r}: choose one of {', '.join(MODES)}")
        if self.weight is None:
            object.__setattr__(self, "weight", "adaptive" if self.mode == "pse" else 0.0)
        if self.mode != "pse" and self.weight == "adaptive":
            raise ConfigError(
                f"pse.weight=adaptive needs pse=pse (the consistency loss), not pse={self.mode}"
            )
        if self.ratio not in RATIOS:
            raise ConfigError(
                f"unknown pse.ratio {self.ratio!r}: choose one of {', '.join(RATIOS)}"
            )
        if self.schedule not in SCHEDULES:
            raise ConfigError(
                f"unknown consistency schedule {self.schedule!r}: choose one of "
                f"{', '.join(SCHEDULES)}"
            )
        if isinstance(self.weight, str):
            if self.weight != "adaptive":
                raise ConfigError(
                    f"pse.weight must be a number >= 0 or 'adaptive', got {self.weight!r}"
                )
        elif self.weight < 0:
            raise ConfigError("consistency weights must be >= 0")
        if self.weight_end < 0 or self.value_weight < 0 or self.adaptive_max < 0:
            raise ConfigError("consistency weights must be >= 0")
        if self.adaptive_scale <= 0 or self.remeasure_every < 1 or self.measure_samples < 2:
            raise ConfigError(
                "adaptive_scale must be > 0, remeasure_every >= 1, measure_samples >= 2"
            )
        if isinstance(self.images, bool) or not (
            self.images == "all" or (isinstance(self.images, int) and self.images >= 1)
        ):
            raise ConfigError(
                f"pse.images must be 'all' or a whole number >= 1 (images drawn per real sample), "
                f"got {self.images!r}"
            )
        if not 0 <= self.floor < 1:
            raise ConfigError(
                "pse.floor must be in [0, 1) (a trust below which an element is left out), got "
                f"{self.floor}"
            )
        if self.replay not in REPLAYS:
            raise ConfigError(
                f"unknown pse.replay {self.replay!r}: choose one of {', '.join(REPLAYS)}"
            )
        if self.sampled and self.ratio == "transformed":
            raise ConfigError(
                "pse.ratio=transformed needs pse.images=all (its denominator is the behaviour "
                "policy on every element's stream)"
            )
        if self.trust not in TRUSTS:
            raise ConfigError(
                f"unknown pse.trust {self.trust!r}: choose one of {', '.join(TRUSTS)}"
            )
        if self.trust == "local" and not self.adaptive:
            raise ConfigError(
                "pse.trust=local needs pse=pse with pse.weight=adaptive (its trust is measured), "
                f"not pse={self.mode} pse.weight={self.weight}"
            )
        if not 0 <= self.fade <= 1:
            raise ConfigError(f"pse.fade must be in [0, 1] (a share of training), got {self.fade}")

    @property
    def augments(self) -> bool:
        return self.mode in ("da", "pse")

    @property
    def adaptive(self) -> bool:
        return self.mode == "pse" and self.weight == "adaptive"

    @property
    def sampled(self) -> bool:
        """Each real sample is augmented by ``images`` drawn elements, not by every element."""
        return self.augments and self.images != "all"

    def num_images(self, group_size: int) -> int:
        """Images per real sample besides the real one: ``images``, or ``G - 1`` for ``all``;
        a ``ConfigError`` when the group has fewer non-identity elements than asked for."""
        if self.images == "all":
            return group_size - 1
        if self.images > group_size - 1:
            raise ConfigError(
                f"pse.images={self.images} exceeds the group's {group_size - 1} non-identity "
                f"elements (|G| = {group_size}): use at most {group_size - 1}, or pse.images=all"
            )
        return self.images

    @property
    def transformed_ratio(self) -> bool:
        """The rollout must score actions on every transformed observation stream."""
        return self.augments and self.ratio == "transformed"

    def element_weights(self, progress, trust):
        """``(consistency [G], share [G])``: per-element consistency weights and the weight of each
        element's augmented samples against the real ones, at training ``progress`` in [0, 1]
        for the measured per-element ``trust [G]`` (1 for the identity).

        Fixed weights: every element gets the scheduled weight, every augmented sample counts as
        much as a real one. Adaptive: ``element_trust`` (the measured trust; with ``fade`` > 0
        full trust early, fading to it), times ``adaptive_max`` for the consistency term.
        """
        trust = jnp.asarray(trust, jnp.float32)
        if self.mode != "pse":  # no consistency term; every augmented sample counts fully
            return jnp.zeros(trust.shape, jnp.float32), jnp.ones_like(trust)
        if not self.adaptive:
            w = consistency_weight(self.schedule, self.weight, self.weight_end, progress)
            return jnp.full(trust.shape, w, jnp.float32), jnp.ones_like(trust)
        t = element_trust(trust, progress, self.fade)
        t = jnp.where(t >= self.floor, t, 0.0).at[..., 0].set(1.0)
        return self.adaptive_max * t, t


def element_trust(trust: jax.Array, progress, fade: float) -> jax.Array:
    """Trust ``[G]`` at training ``progress``: the measured ``trust`` when ``fade`` is 0 (the
    default); else full (1) at the start, moving linearly to the measured trust by
    ``progress = fade``, the measured value after.

    An element measured exact (trust 1) keeps full weight for the whole run either way. A fade
    gives a broken element a head start (full trust early in training); on wildlife it bought
    speed where the symmetry nearly holds and cost final return where it breaks (docs/design.md §5).
    """
    if fade <= 0:
        return trust
    early = jnp.clip(1.0 - jnp.asarray(progress, jnp.float32) / fade, 0.0, 1.0)
    return trust + (1.0 - trust) * early


def adaptive_trust(eps, eps_se, mmd2, mmd2_se, reward_scale, gamma: float, scale: float):
    """How much to trust the symmetry, in ``(0, 1]``, from measured breaking (Proposition 1).

    Proposition 1 bounds the value error of assuming symmetry by ``(eps + gamma delta)/(1-gamma)``,
    ``delta`` being a discrepancy of expected *values* of next states. Our ``delta`` is a kernel MMD
    of next states; a value function of range ``V ~ R/(1-gamma)`` changes its expectation by about
    ``V * MMD`` (for functions in the kernel's RKHS), so relative to the value scale ``V`` the
    bound reads ``rho = eps / R + gamma * delta / (1 - gamma)``, with ``R`` the scale of per-step
    rewards. Only breaking that is statistically there counts (the ``1/(1 - gamma)`` amplifies
    estimation noise a hundredfold): ``delta`` is the root of a 3-standard-error lower confidence
    bound of the mean MMD^2, ``eps`` (already less its noise floor) enters as its own
    3-standard-error lower bound ``eps - 3 eps_se``; both are zero when their bound is negative.
    The trust is ``1 / (1 + rho / scale)``: 1 for an exact symmetry, 1/2 when the bound equals
    ``scale`` value ranges, and towards 0 as breaking compounds over the horizon.
    """
    delta_eff = jnp.sqrt(jnp.maximum(mmd2 - 3.0 * mmd2_se, 0.0))
    eps_eff = jnp.maximum(eps - 3.0 * eps_se, 0.0)
    rho = eps_eff / jnp.maximum(reward_scale, 1e-6) + gamma * delta_eff / (1.0 - gamma)
    return 1.0 / (1.0 + rho / scale)
