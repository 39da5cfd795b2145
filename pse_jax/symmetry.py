"""Group actions as stacked matrices, built from a declared feature layout.

A finite planar group (C4 or D4) is given by its 2x2 integer matrices ``R_g`` acting on 2-D
vectors. Every other representation is derived from ``R_g``:

* a 2-D vector block (a relative position, a velocity, a heading ``(cos, sin)``) gets ``R_g``;
* a square grid block (``n x n`` cells, flat index ``x * n + y``) gets the permutation that sends
  the cell at centred coordinate ``c`` to the cell at ``R_g c`` (rotation about the grid centre);
* a move-action set (each action a displacement) gets the permutation ``a -> a'`` with
  ``d_{a'} = R_g d_a``;
* an invariant block (an agent id, a time feature) gets the identity.

``Group`` stacks the resulting matrices over the group: ``obs (|G|, d_obs, d_obs)``,
``state (|G|, d_state, d_state)``, ``action (|G|, n_act, n_act)``. A column vector ``x`` is mapped
to ``M_g @ x``; augmenting a batch is one ``einsum`` (see ``pse_jax.pse``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pse_jax.errors import ConfigError

# ----------------------------------------------------------------------------------------------
# Planar groups
# ----------------------------------------------------------------------------------------------

_ROT90 = np.array([[0, -1], [1, 0]], dtype=np.int64)  # counter-clockwise quarter turn
_FLIP = np.array([[1, 0], [0, -1]], dtype=np.int64)  # reflection across the x axis


class GroupError(ConfigError):
    """A group or a layout that does not fit: raised with a message that says what is wrong."""


def planar_group(name: str) -> tuple[np.ndarray, tuple[str, ...]]:
    """The 2x2 integer matrices of a planar point group and the names of its elements.

    ``trivial`` (identity only), ``c2`` (half turns), ``c4`` (quarter turns), ``d4`` (the eight
    symmetries of the square). The identity is always element 0.
    """
    rots = [np.linalg.matrix_power(_ROT90, k) for k in range(4)]
    if name == "trivial":
        mats, names = [rots[0]], ["e"]
    elif name == "c2":
        mats, names = [rots[0], rots[2]], ["e", "r180"]
    elif name == "c4":
        mats, names = rots, ["e", "r90", "r180", "r270"]
    elif name == "d4":
        mats = rots + [r @ _FLIP for r in rots]
        names = ["e", "r90", "r180", "r270", "f", "r90f", "r180f", "r270f"]
    else:
        raise GroupError(f"unknown group {name!r}: choose one of trivial, c2, c4, d4")
    return np.stack(mats), tuple(names)


# ----------------------------------------------------------------------------------------------
# Layout blocks
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Vec2:
    """A 2-D vector in the arena frame (rotates and reflects with ``R_g``)."""

    name: str

    @property
    def dim(self) -> int:
        return 2

    def matrix(self, rot: np.ndarray) -> np.ndarray:
        return rot.astype(np.float64)


@dataclasses.dataclass(frozen=True)
class Grid:
    """A square ``size x size`` grid with ``channels`` stacked channels, channel-major.

    Cell ``(x, y)`` of a channel has flat index ``x * size + y``; the group rotates cells about
    the grid centre.
    """

    name: str
    size: int
    channels: int = 1

    @property
    def dim(self) -> int:
        return self.channels * self.size * self.size

    def matrix(self, rot: np.ndarray) -> np.ndarray:
        n = self.size
        perm = grid_permutation(n, rot)
        one = np.zeros((n * n, n * n))
        one[perm, np.arange(n * n)] = 1.0
        return np.kron(np.eye(self.channels), one)


@dataclasses.dataclass(frozen=True)
class Invariant:
    """Features the group leaves alone (ids, time, distances, counts)."""

    name: str
    size: int

    @property
    def dim(self) -> int:
        return self.size

    def matrix(self, rot: np.ndarray) -> np.ndarray:
        return np.eye(self.size)


Block = Vec2 | Grid | Invariant


def grid_permutation(size: int, rot: np.ndarray) -> np.ndarray:
    """``perm[i]`` = flat index of the cell that cell ``i`` moves to under ``rot``."""
    xs, ys = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    coords = np.stack([xs.ravel(), ys.ravel()], axis=0).astype(np.float64)
    centre = (size - 1) / 2.0
    moved = rot @ (coords - centre) + centre
    moved = np.rint(moved).astype(np.int64)
    return moved[0] * size + moved[1]


def layout_matrix(blocks: Sequence[Block], rot: np.ndarray) -> np.ndarray:
    """Block-diagonal matrix of a whole layout for one group element."""
    mats = [b.matrix(rot) for b in blocks]
    dim = sum(m.shape[0] for m in mats)
    out = np.zeros((dim, dim))
    i = 0
    for m in mats:
        k = m.shape[0]
        out[i : i + k, i : i + k] = m
        i += k
    return out


def layout_dim(blocks: Sequence[Block]) -> int:
    return sum(b.dim for b in blocks)


def check_layout(blocks: Sequence[Block], expected_dim: int, what: str) -> None:
    """Raise ``GroupError`` naming the slices when a layout does not cover ``expected_dim``."""
    total = layout_dim(blocks)
    if total != expected_dim:
        spans, i = [], 0
        for b in blocks:
            spans.append(f"{b.name}[{i}:{i + b.dim}]")
            i += b.dim
        raise GroupError(
            f"{what} layout covers {total} features but the env's {what} has {expected_dim}: "
            + ", ".join(spans)
        )
    for b in blocks:
        if isinstance(b, Grid) and b.size < 1:
            raise GroupError(f"{what} layout block {b.name!r}: grid size must be >= 1")


# Move actions: stay, up, right, down, left (docs/design.md §7), displacement per action.
MOVES_5 = np.array([[0, 0], [0, 1], [1, 0], [0, -1], [-1, 0]], dtype=np.int64)


def move_action_matrix(moves: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Permutation matrix ``K`` with ``K @ onehot(a) = onehot(a')`` where ``d_a' = R d_a``."""
    moves = np.asarray(moves)
    n = len(moves)
    moved = (rot @ moves.T).T
    out = np.zeros((n, n))
    for a in range(n):
        hits = np.nonzero((moves == moved[a]).all(axis=1))[0]
        if len(hits) != 1:
            raise GroupError(
                f"move set is not closed under the group: displacement {moved[a].tolist()} "
                f"(image of action {a}) is not one of the actions"
            )
        out[hits[0], a] = 1.0
    return out


# ----------------------------------------------------------------------------------------------
# The group object
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class Group:
    """A finite group acting on observations, global states and actions by matrices.

    ``vec`` holds the underlying 2x2 matrices (used by ``transform_state`` of the envs);
    ``inverse[g]`` is the index of ``g^-1`` and ``table[g, h]`` the index of ``g h``.
    """

    vec: jnp.ndarray  # (G, 2, 2)
    obs: jnp.ndarray  # (G, d_obs, d_obs)
    state: jnp.ndarray  # (G, d_state, d_state)
    action: jnp.ndarray  # (G, n_act, n_act) for discrete actions, (G, d_act, d_act) continuous
    inverse: jnp.ndarray  # (G,) int32
    table: jnp.ndarray  # (G, G) int32
    names: tuple[str, ...] = struct.field(pytree_node=False)
    discrete: bool = struct.field(pytree_node=False, default=True)

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def action_perm(self) -> jnp.ndarray:
        """``(G, n_act)`` int table: ``action_perm[g, a]`` is the image of discrete action ``a``."""
        return jnp.argmax(self.action, axis=1).astype(jnp.int32)


def build_group(
    name: str,
    obs_layout: Sequence[Block],
    state_layout: Sequence[Block],
    action_matrices,
    obs_dim: int,
    state_dim: int,
    discrete: bool = True,
) -> Group:
    """Build and validate a ``Group`` from layouts.

    ``action_matrices`` is a function ``rot -> (n_act, n_act)`` matrix (e.g. a partial of
    ``move_action_matrix``).
    """
    rots, names = planar_group(name)
    check_layout(obs_layout, obs_dim, "observation")
    check_layout(state_layout, state_dim, "global state")
    obs = np.stack([layout_matrix(obs_layout, r) for r in rots])
    state = np.stack([layout_matrix(state_layout, r) for r in rots])
    action = np.stack([np.asarray(action_matrices(r), dtype=np.float64) for r in rots])
    table, inverse = validate_group(
        rots, {"observation": obs, "global state": state, "action": action}
    )
    with jax.ensure_compile_time_eval():  # concrete arrays even when first built inside a trace
        return _make_group(rots, obs, state, action, inverse, table, names, discrete)


def _make_group(rots, obs, state, action, inverse, table, names, discrete) -> Group:
    return Group(
        vec=jnp.asarray(rots, jnp.float32),
        obs=jnp.asarray(obs, jnp.float32),
        state=jnp.asarray(state, jnp.float32),
        action=jnp.asarray(action, jnp.float32),
        inverse=jnp.asarray(inverse, jnp.int32),
        table=jnp.asarray(table, jnp.int32),
        names=names,
        discrete=discrete,
    )


def validate_group(generators: np.ndarray, reps: dict[str, np.ndarray], atol: float = 1e-6):
    """Check the group laws on ``generators`` (the 2x2 matrices) and on every representation.

    Identity first, closure (every product is an element, with one multiplication table shared by
    all representations, so each is a homomorphism), inverses, and orthogonality. Returns the
    multiplication table and the inverse index. Raises ``GroupError`` on the first violation.
    """
    g = len(generators)
    flat = generators.reshape(g, -1)
    if not np.allclose(generators[0], np.eye(generators.shape[-1])):
        raise GroupError("element 0 of the group must be the identity")
    if len({tuple(r) for r in flat.tolist()}) != g:
        raise GroupError("the group has repeated elements")
    table = np.zeros((g, g), dtype=np.int64)
    for i in range(g):
        for j in range(g):
            prod = (generators[i] @ generators[j]).reshape(-1)
            hits = np.nonzero(np.all(np.isclose(flat, prod, atol=atol), axis=1))[0]
            if len(hits) != 1:
                raise GroupError(f"not closed: element {i} times element {j} is not in the group")
            table[i, j] = hits[0]
    inverse = np.array(
        [int(np.nonzero(table[i] == 0)[0][0]) if (table[i] == 0).any() else -1 for i in range(g)]
    )
    if (inverse < 0).any():
        raise GroupError("some element has no inverse in the group")
    for what, mats in reps.items():
        if mats.shape[0] != g:
            raise GroupError(
                f"{what} representation has {mats.shape[0]} matrices, the group has {g}"
            )
        d = mats.shape[-1]
        if not np.allclose(mats[0], np.eye(d), atol=atol):
            raise GroupError(f"{what} matrix of the identity element is not the identity")
        for i in range(g):
            if not np.allclose(mats[i] @ mats[i].T, np.eye(d), atol=atol):
                raise GroupError(f"{what} matrix of element {i} is not orthogonal")
            for j in range(g):
                if not np.allclose(mats[i] @ mats[j], mats[table[i, j]], atol=atol):
                    raise GroupError(
                        f"{what} representation breaks closure: M[{i}] @ M[{j}] != M[{table[i, j]}]"
                    )
            if not np.allclose(mats[i] @ mats[inverse[i]], np.eye(d), atol=atol):
                raise GroupError(
                    f"{what} matrix of element {i} times its inverse is not the identity"
                )
    return table, inverse
