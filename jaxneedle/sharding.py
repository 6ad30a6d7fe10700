"""Spreading a batch of sequences over devices with ``jax.sharding``.

The leading (batch) axis of every array is split over a 1-D ``Mesh`` named "batch"
(``NamedSharding(mesh, P("batch"))``).  With one device this is a no-op.  For several
hosts, call ``jax.distributed.initialize()`` first on every host; ``jax.devices()`` then
lists the devices of all hosts and the same code shards over them.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def batch_mesh(devices=None) -> Mesh:
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devices), ("batch",))


def shard_batch(tree, devices=None):
    """Place a pytree whose leaves share a leading batch axis B onto the mesh.

    Uses as many devices as divide B (falls back to fewer devices if B is not a
    multiple of the device count).
    """
    devices = list(jax.devices() if devices is None else devices)
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves or len(devices) <= 1:
        return tree
    b = leaves[0].shape[0]
    n = len(devices)
    while b % n:
        n -= 1
    if n <= 1:
        return tree
    mesh = batch_mesh(devices[:n])
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, sharding), tree)
