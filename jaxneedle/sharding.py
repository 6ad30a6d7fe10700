"""Spreading a batch of sequences over devices with ``jax.sharding``.

The leading (batch) axis of every array is split over a 1-D ``Mesh`` whose one axis
is named ``"batch"`` (``NamedSharding(mesh, PartitionSpec("batch"))``), and
``map_batch`` runs the filter on each device's slice of the batch with
``jax.shard_map``.  The sequences are independent, so the devices never talk: each
one runs its own scan and takes its own decisions (skip an all-padding frame,
re-initialise a lost track) on its own slice.  Under a plain ``jit`` of the whole
batch those decisions are ``jnp.any`` over the global batch, an all-reduce on every
frame (on 2 simulated CPU devices that made ``track_batch`` 0.7x as fast as on one).
With one device ``shard_batch`` is a no-op and ``track_batch`` calls the filter
directly.

A batch whose size B is not a multiple of the device count D is padded to the next
multiple with copies of its last element, so every device gets the same share; the
caller keeps the first B results (``jaxneedle.api.track_batch`` does).  Typed PRNG
key arrays (``jax.random.key``) are padded and placed like any other leaf.

Several hosts (multi-process JAX, e.g. a GPU cluster): on every host, before any
other JAX call, run::

    import jax

    jax.distributed.initialize()

(the coordinator address, process count and process id come from the cluster
environment, e.g. SLURM, Open MPI or Cloud TPU, or are passed as arguments).

``jax.devices()`` then lists the devices of *all* processes, ``jax.local_devices()``
those of this process.  ``track_batch`` converts its results to NumPy on the host, so
it needs every shard to be addressable by the calling process: in a multi-process job
give each process its own share of the sequences and call
``track_batch(my_share, ..., devices=jax.local_devices())`` (no communication
between processes; gather the results with your own job tooling, or with
``jax.experimental.multihost_utils.process_allgather``).  Passing the global
``jax.devices()`` of a multi-process job to ``track_batch`` is not supported.

Results: the same as the single-device run to float32 round-off, usually bitwise (the
per-sequence computation is identical on every device, but XLA may compile the
sharded program with different fusion and reduction order, so bitwise equality across
device counts is not promised).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices`` (default ``jax.devices()``)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices: expected at least one device, got none")
    return Mesh(np.array(devices), ("batch",))


def padded_size(batch_size: int, num_devices: int) -> int:
    """The smallest multiple of ``num_devices`` that is >= ``batch_size``."""
    return -(-batch_size // num_devices) * num_devices


def _pad_leading(a, total: int):
    extra = total - a.shape[0]
    if extra == 0:
        return a
    tail = jnp.repeat(a[-1:], extra, axis=0)
    return jnp.concatenate([a, tail], axis=0)


def map_batch(fn, mesh: Mesh):
    """``fn(batched, replicated)`` run on every device of ``mesh`` for its slice of the
    leading axis of ``batched`` (``replicated`` is given whole to every device).

    ``fn`` must treat the elements of the batch independently (no reduction across the
    batch that changes a value); then the result equals ``fn`` on the whole batch, and
    the mapped function has no cross-device communication.  Its output is sharded
    like ``batched``.  (``check_vma=False``: ``fn``'s ``lax.cond``s take per-device
    predicates, which the varying-axis checker would reject.)
    """
    batch, whole = PartitionSpec("batch"), PartitionSpec()
    return jax.shard_map(fn, mesh=mesh, in_specs=(batch, whole), out_specs=batch, check_vma=False)


def shard_batch(tree, devices=None):
    """Place a pytree whose leaves share a leading batch axis B onto the batch mesh.

    Args:
      tree: arrays (typed PRNG keys included) with a common leading axis B >= 1.
      devices: the devices to use, default ``jax.devices()`` (all hosts' devices after
        ``jax.distributed.initialize()``).

    Returns:
      The tree, sharded over the devices along the leading axis; with D > 1 devices its
      leading axis is padded to ``padded_size(B, D)`` with copies of element B - 1.
      With one device the tree is returned unchanged.

    Raises:
      ValueError: leaves with different leading sizes.
    """
    devices = list(jax.devices() if devices is None else devices)
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves or len(devices) <= 1:
        return tree
    sizes = {int(np.shape(a)[0]) for a in leaves}
    if len(sizes) != 1:
        raise ValueError(f"tree: expected one leading batch size, got {sorted(sizes)}")
    total = padded_size(sizes.pop(), len(devices))
    sharding = NamedSharding(batch_mesh(devices), PartitionSpec("batch"))
    return jax.tree_util.tree_map(lambda a: jax.device_put(_pad_leading(a, total), sharding), tree)
