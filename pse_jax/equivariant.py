"""Linear layers equivariant to a finite group, built by projection (the symmetrizer of van der Pol
et al., "MDP Homomorphic Networks"): any group with matrices gets equivariant layers, none written
by hand.

A representation is a stack of orthogonal matrices ``rho (|G|, d, d)``, one per group element in
the group's order. The weights ``W (d_out, d_in)`` with ``rho_out(g) W = W rho_in(g)`` for every
``g`` are the image of the projector ``W -> mean_g rho_out(g)^T W rho_in(g)``; its orthonormal
basis is computed once in numpy (``equivariant_basis``), and a layer's parameters are the
coefficients of its weights and biases in that basis, so the layer is equivariant for any values
of them: at initialisation and after every gradient step. Features are *fields*: ``(rep, m)`` is
``m`` copies of ``rep``, laid out copy-major (copy ``c``, component ``a`` at ``c * rep.dim + a``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn


@dataclasses.dataclass(frozen=True, eq=False)
class Rep:
    """A representation: ``mats[g]`` is the orthogonal matrix of element ``g``. Hashable by value
    (layers are static configuration)."""

    name: str
    mats: np.ndarray  # (G, d, d)

    @property
    def dim(self) -> int:
        return self.mats.shape[-1]

    @property
    def size(self) -> int:
        return self.mats.shape[0]

    def _key(self):
        return self.name, self.mats.shape, np.asarray(self.mats, np.float64).tobytes()

    def __eq__(self, other):
        return isinstance(other, Rep) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())


Fields = Sequence[tuple[Rep, int]]


def rep(name: str, mats) -> Rep:
    """A ``Rep`` of matrices (checked: square, orthogonal, the identity first)."""
    mats = np.asarray(mats, np.float64)
    if mats.ndim != 3 or mats.shape[1] != mats.shape[2]:
        raise ValueError(
            f"representation {name!r}: need (G, d, d) matrices, got shape {mats.shape}"
        )
    eye = np.eye(mats.shape[-1])
    if not np.allclose(mats[0], eye) or not np.allclose(np.einsum("gij,gkj->gik", mats, mats), eye):
        raise ValueError(
            f"representation {name!r}: the matrices must be orthogonal, the identity first"
        )
    return Rep(name, mats)


def trivial(size: int) -> Rep:
    """Every element acts as the identity on one feature (an invariant)."""
    return Rep("trivial", np.ones((size, 1, 1)))


def regular(table) -> Rep:
    """The regular representation from the multiplication table ``table[g, h] = index of g h``:
    element ``g`` sends basis vector ``e_h`` to ``e_{g h}`` (a permutation of ``|G|`` features)."""
    table = np.asarray(table)
    G = len(table)
    mats = np.zeros((G, G, G))
    for g in range(G):
        mats[g, table[g], np.arange(G)] = 1.0
    return Rep("regular", mats)


@functools.cache
def equivariant_basis(out: Rep, inp: Rep) -> np.ndarray:
    """``(r, d_out, d_in)``: an orthonormal basis (in the Frobenius inner product) of the ``W``
    with ``out(g) W = W inp(g)`` for every element, ``r`` possibly 0."""
    if out.size != inp.size:
        raise ValueError(
            f"representations of different groups: {out.name} has {out.size} elements, "
            f"{inp.name} {inp.size}"
        )
    a, b = out.dim, inp.dim
    # row-major vec(A W B) = kron(A, B^T) vec(W); averaged over g (and so over g^-1)
    # with A = out^T, B = inp
    projector = np.einsum("gij,gkl->ikjl", out.mats, inp.mats).reshape(a * b, a * b) / out.size
    values, vectors = np.linalg.eigh((projector + projector.T) / 2)
    return vectors[:, values > 0.5].T.reshape(-1, a, b)


class EquivariantDense(nn.Module):
    """``x [..., d_in] -> [..., d_out]``, equivariant from ``in_fields`` to ``out_fields``: the
    weight block from each input field to each output field is ``sum_k c_k B_k`` over that pair's
    basis, the bias of each output field lies in its invariant subspace. The coefficients are
    drawn so that the weights have about the variance ``gain^2 / fan_in`` (as He/orthogonal
    initialisation gives); biases start at zero."""

    out_fields: Fields
    in_fields: Fields
    gain: float = 1.0

    def setup(self):
        fan_in = sum(m * r.dim for r, m in self.in_fields)
        coefficients, bias_coefficients = {}, {}
        for o, (ro, mo) in enumerate(self.out_fields):
            for i, (ri, mi) in enumerate(self.in_fields):
                basis = equivariant_basis(ro, ri)
                if len(basis):
                    std = self.gain * math.sqrt(ro.dim * ri.dim / (len(basis) * fan_in))
                    coefficients[f"w{o}_{i}"] = self.param(
                        f"w{o}_{i}", nn.initializers.normal(std), (mo, mi, len(basis)), jnp.float32
                    )
            if len(equivariant_basis(ro, trivial(ro.size))):
                bias_coefficients[f"b{o}"] = self.param(
                    f"b{o}",
                    nn.initializers.zeros,
                    (mo, len(equivariant_basis(ro, trivial(ro.size)))),
                    jnp.float32,
                )
        self.coefficients, self.bias_coefficients = coefficients, bias_coefficients

    def weights(self) -> tuple[jax.Array, jax.Array]:
        """``(W [d_in, d_out], b [d_out])`` of ``x @ W + b`` (as a dense layer's
        kernel and bias)."""
        rows, biases = [], []
        for o, (ro, mo) in enumerate(self.out_fields):
            cols = []
            for i, (ri, mi) in enumerate(self.in_fields):
                if f"w{o}_{i}" not in self.coefficients:
                    cols.append(jnp.zeros((mo * ro.dim, mi * ri.dim), jnp.float32))
                    continue
                block = jnp.einsum(
                    "oik,kab->oaib",
                    self.coefficients[f"w{o}_{i}"],
                    jnp.asarray(equivariant_basis(ro, ri), jnp.float32),
                )
                cols.append(block.reshape(mo * ro.dim, mi * ri.dim))
            rows.append(jnp.concatenate(cols, axis=1))
            if f"b{o}" in self.bias_coefficients:
                invariant = equivariant_basis(ro, trivial(ro.size))[..., 0]  # (r, d)
                biases.append(
                    (self.bias_coefficients[f"b{o}"] @ jnp.asarray(invariant, jnp.float32)).reshape(
                        -1
                    )
                )
            else:
                biases.append(jnp.zeros((mo * ro.dim,), jnp.float32))
        return jnp.concatenate(rows, axis=0).T, jnp.concatenate(biases)

    def __call__(self, x):
        fan_in = sum(m * r.dim for r, m in self.in_fields)
        if x.shape[-1] != fan_in:
            raise ValueError(
                f"EquivariantDense: input has {x.shape[-1]} features, its fields {fan_in}"
            )
        kernel, bias = self.weights()
        return x @ kernel + bias


def field_dim(fields: Fields) -> int:
    return sum(m * r.dim for r, m in fields)
