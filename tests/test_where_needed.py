"""``filter._apply_where_needed``: ``step_batch``'s way of annealing and re-seeding only
the sequences of a batch that need it.

Reference: ``_where_batch(need, vmap(fn)(u, frames, scenes), u)`` (``fn`` computed for
every sequence and kept where needed): integers and PRNG keys exactly, floats to an ulp
(XLA:CPU vectorises a batch of 7 and a chunk of 1 differently: ``sin`` differed by
1.2e-7 there).  A debug callback counts the sequences ``fn`` was computed for.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxneedle import filter as pf

B, N = 7, 5


class _U(NamedTuple):
    x: jax.Array  # (B, N)
    key: jax.Array  # (B,) typed keys
    n: jax.Array  # (B,) int32


def _inputs():
    u = _U(
        x=jnp.arange(B * N, dtype=jnp.float32).reshape(B, N) / 10.0,
        key=jax.random.split(jax.random.key(3), B),
        n=jnp.arange(B, dtype=jnp.int32),
    )
    frames = jnp.linspace(-1.0, 1.0, B)
    scenes = jnp.arange(B, dtype=jnp.int32)  # each sequence's index, seen by the callback
    return u, frames, scenes


def _fn(calls):
    def fn(u, f, s):
        jax.debug.callback(lambda i: calls.append(int(i)), s)
        k1, k2 = jax.random.split(u.key)
        x = jnp.sin(u.x) * f + jax.random.normal(k1, u.x.shape)
        return _U(x=x, key=k2, n=u.n + 10 * (s + 1))

    return fn


def _leaves(tree):
    out = []
    for a in jax.tree_util.tree_leaves(tree):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a = jax.random.key_data(a)
        out.append(np.asarray(a))
    return out


NEEDS = {
    "none": [],
    "one, last": [6],
    "three, scattered": [0, 3, 5],
    "four": [1, 2, 4, 6],
    "all": list(range(B)),
}


@pytest.mark.parametrize("chunk", [1, 3, 7])
def test_equals_computing_every_sequence_and_computes_only_the_needed(chunk):
    u, frames, scenes = _inputs()
    ref_calls, calls = [], []
    want_fn = jax.jit(
        lambda n_: pf._where_batch(n_, jax.vmap(_fn(ref_calls))(u, frames, scenes), u)
    )
    got_fn = jax.jit(lambda n_: pf._apply_where_needed(_fn(calls), n_, u, frames, scenes, chunk))
    k = min(B, chunk)
    for name, which in NEEDS.items():
        need = jnp.zeros(B, bool).at[jnp.asarray(which, jnp.int32)].set(True)
        calls.clear()
        want, got = want_fn(need), got_fn(need)
        jax.effects_barrier()
        for a, b in zip(_leaves(got), _leaves(want), strict=True):
            if a.dtype.kind == "f":
                np.testing.assert_allclose(a, b, rtol=3e-7, atol=3e-7, err_msg=name)
            else:
                np.testing.assert_array_equal(a, b, err_msg=name)
        count = len(which)
        if count == 0:
            expected = 0
        elif k == B:
            expected = B  # the whole batch at once
        else:
            expected = k * -(-count // k)  # the chunks up to the last needing sequence
        assert len(calls) == expected, (name, sorted(calls))
        assert set(which) <= set(calls), (name, sorted(calls))


def test_reverse_differentiable():
    """Gradients through the gathered chunks equal those of the reference."""
    u, frames, scenes = _inputs()
    need = jnp.zeros(B, bool).at[jnp.asarray([1, 4], jnp.int32)].set(True)

    def fn(u_, f, s):
        return u_._replace(x=jnp.sin(u_.x) * f * f)

    def loss_got(f):
        return jnp.sum(pf._apply_where_needed(fn, need, u, f, scenes, 1).x ** 2)

    def loss_want(f):
        return jnp.sum(pf._where_batch(need, jax.vmap(fn)(u, f, scenes), u).x ** 2)

    g_got = jax.jit(jax.grad(loss_got))(frames)
    g_want = jax.jit(jax.grad(loss_want))(frames)
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_want), rtol=1e-6, atol=1e-6)
    assert np.count_nonzero(np.asarray(g_got)) == 2
