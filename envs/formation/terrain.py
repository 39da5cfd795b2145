"""The formation env's terrain: Perlin gradient noise, the heights it gives a map, and the
heightfield of an episode (the terrain inside the wall ring), its vertex grid and bilinear ground
height under points."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def perlin(key, size: int, res: int) -> jax.Array:
    """Perlin gradient noise ``[size, size]`` on a ``res x res`` lattice spanning the grid."""
    angles = jax.random.uniform(key, (res + 1, res + 1), maxval=2 * math.pi)
    grads = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)  # [gy, gx, 2]
    u = jnp.linspace(0.0, res, size)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, res - 1)
    f = u - i0
    fy, fx = f[:, None], f[None, :]
    iy, ix = i0[:, None], i0[None, :]

    def corner(dy, dx):
        g = grads[iy + dy, ix + dx]
        return g[..., 0] * (fx - dx) + g[..., 1] * (fy - dy)

    sx, sy = _fade(fx), _fade(fy)
    bottom = corner(0, 0) + sx * (corner(0, 1) - corner(0, 0))
    top = corner(1, 0) + sx * (corner(1, 1) - corner(1, 0))
    return bottom + sy * (top - bottom)


def terrain_heights(key, size: int, noise_cm, base_res: int = 4, octaves: int = 2) -> jax.Array:
    """Heights in metres, in ``[0, noise_cm / 100]``, exactly 0 when ``noise_cm == 0``."""
    keys = jax.random.split(key, octaves)
    p = sum(0.5**k * perlin(keys[k], size, base_res * 2**k) for k in range(octaves))
    lo, hi = p.min(), p.max()
    unit = (p - lo) / jnp.maximum(hi - lo, 1e-6)
    return unit * (noise_cm / 100.0)


class FormationTerrain:
    """The heightfield of a ``FormationChange`` (a mixin without fields: it reads the env's
    ``grid``, ``half_width`` and ``wall_height``)."""

    @property
    def cell(self) -> float:
        return 2 * self.half_width / (self.grid - 1)

    def vertex_coords(self) -> np.ndarray:
        """Vertex coordinates along one axis, exactly antisymmetric about 0."""
        n = self.grid
        return self.half_width * (2 * np.arange(n) - (n - 1)) / (n - 1)

    def hfield(self, terrain) -> jax.Array:
        """Heights ``[grid, grid]`` (metres): the terrain inside a 2-vertex wall ring."""
        n = self.grid
        idx = np.arange(n)
        ring = np.minimum(idx, n - 1 - idx) < 2
        return jnp.where(jnp.asarray(ring[:, None] | ring[None, :]), self.wall_height, terrain)

    def ground_height(self, terrain, xy) -> jax.Array:
        """Bilinear terrain height (metres) under points ``xy [k, 2]``."""
        n = self.grid
        u = (xy + self.half_width) / self.cell
        i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, n - 2)
        f = u - i0
        cx, cy = i0[:, 0], i0[:, 1]
        fx, fy = f[:, 0], f[:, 1]
        h00, h01 = terrain[cy, cx], terrain[cy, cx + 1]
        h10, h11 = terrain[cy + 1, cx], terrain[cy + 1, cx + 1]
        return (1 - fy) * ((1 - fx) * h00 + fx * h01) + fy * ((1 - fx) * h10 + fx * h11)

    def draw_terrain(self, key, params):
        """This episode's terrain heights: the fixed map of ``params.terrain_seed`` (a
        ``FormationParams``) when it is >= 0, else one drawn from ``key``."""
        fixed = jax.random.PRNGKey(jnp.maximum(params.terrain_seed, 0))
        k = jax.tree_util.tree_map(
            lambda a, b: jnp.where(params.terrain_seed >= 0, a, b), fixed, key
        )
        return terrain_heights(k, self.grid, params.noise)
