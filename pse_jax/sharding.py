"""Seeds across devices: JAX's own SPMD over the seed axis, no home-made scheduler.

A run is ``jax.jit(jax.vmap(train))(keys)`` (see ``pse_jax.train``). To spread the seeds over
several devices, put the *inputs* on a 1-D mesh with the seed axis partitioned, and call the same
jitted function: XLA's sharding propagation partitions the vmapped program along that axis, each
device runs its block of seeds, and the outputs come back sharded the same way. Seeds never talk
to each other, so no collectives are inserted. Nothing here loops over devices or seeds::

    mesh = seed_mesh()
    keys = shard_seeds(jax.random.split(key, 8), mesh)
    state, metrics = jax.jit(jax.vmap(make_train(cfg, env)))(keys)

Indivisible seed counts: ``shard_seeds`` raises a ``ValueError`` naming the number of seeds and
devices rather than silently replicating (a replicated seed axis would make every device compute
every seed: correct, but no faster, and easy not to notice). Check with ``can_shard`` first, or
pick a multiple of ``jax.device_count()``. Leaves without a leading axis (scalars) are replicated.

Several processes (``pse_jax.distributed``): the mesh spans the devices of every process, each
process computes the same host arrays and ``shard_seeds`` feeds each device only its own block
(``jax.make_array_from_callback``); the outputs are global arrays, read back with
``pse_jax.distributed.gather``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

SEED_AXIS = "seeds"


def seed_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: all of them) with axis name ``"seeds"``."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (SEED_AXIS,))


def seed_sharding(mesh: Mesh | None = None) -> NamedSharding:
    """Leading (seed) axis partitioned over ``mesh``: as a jit's in/out sharding for a state
    whose every leaf carries the seed axis, it keeps a chunk's outputs placed like its inputs."""
    return NamedSharding(seed_mesh() if mesh is None else mesh, PartitionSpec(SEED_AXIS))


def can_shard(num_seeds: int, mesh: Mesh | None = None) -> bool:
    """Whether ``num_seeds`` split evenly over the mesh's (default: all) devices."""
    n_dev = (mesh or seed_mesh()).devices.size
    return num_seeds >= 1 and num_seeds % n_dev == 0


def shard_seeds(tree: Any, mesh: Mesh | None = None) -> Any:
    """``tree`` with every leaf's leading (seed) axis partitioned over ``mesh``'s ``"seeds"`` axis.

    Scalar leaves are replicated. A leading axis that does not split evenly over the devices
    raises ``ValueError`` (see the module docstring).
    """
    mesh = seed_mesh() if mesh is None else mesh
    n_dev = mesh.devices.size
    split = NamedSharding(mesh, PartitionSpec(SEED_AXIS))
    replicated = NamedSharding(mesh, PartitionSpec())

    def place(x):
        shape = np.shape(x)
        if len(shape) == 0:
            if jax.process_count() > 1:
                host = np.asarray(x)
                return jax.make_array_from_callback(shape, replicated, lambda index: host)
            return jax.device_put(x, replicated)
        if shape[0] % n_dev:
            raise ValueError(
                f"cannot shard {shape[0]} seeds over {n_dev} devices: the seed count must be a "
                f"multiple of the device count, e.g. {-(-shape[0] // n_dev) * n_dev} (check with "
                "can_shard first)"
            )
        if jax.process_count() > 1:  # each process places only its devices' blocks
            host = np.asarray(x)
            return jax.make_array_from_callback(shape, split, lambda index: host[index])
        return jax.device_put(x, split)

    return jax.tree_util.tree_map(place, tree)
