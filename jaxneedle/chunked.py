"""``vmap`` over a long leading axis in chunks (a jaxlib 0.10 workaround).

jaxlib 0.10's batched LAPACK kernels (``eigh``, triangular solves, ``inv``) split a
large batch over XLA's intra-op thread pool; two such calls running at once on a small
pool wait on each other for ever (on 2 cores: two calls of ~1000 matrices or more).
``vmap_in_chunks`` keeps each call's batch at ``chunk`` or fewer.
"""

from __future__ import annotations

import jax
from jax import lax


def vmap_in_chunks(fn, xs, chunk: int):
    """``jax.vmap(fn)(xs)`` when the leading axis has at most ``chunk`` entries, else
    ``lax.map(fn, xs, batch_size=chunk)`` (the same values, ``chunk`` at a time)."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if n <= chunk:
        return jax.vmap(fn)(xs)
    return lax.map(fn, xs, batch_size=chunk)
