"""vmap_in_chunks: the values of vmap, at most ``chunk`` entries per batched call."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxneedle.chunked import vmap_in_chunks


def _fn(xy):
    x, y = xy
    return {"sum": jnp.sum(x) + y, "outer": jnp.outer(x, x) * y}


def test_equals_vmap_with_and_without_a_remainder():
    rng = np.random.default_rng(0)
    for n, chunk in ((7, 3), (6, 3), (2, 4), (5, 5)):
        xs = (jnp.asarray(rng.normal(size=(n, 4))), jnp.asarray(rng.normal(size=n)))
        got = vmap_in_chunks(_fn, xs, chunk)
        want = jax.vmap(_fn)(xs)
        for k in want:
            assert got[k].shape == want[k].shape
            np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-6)


def test_long_axes_are_mapped_in_chunks_and_short_ones_vmapped():
    def jaxpr(n, chunk):
        return jax.make_jaxpr(lambda x: vmap_in_chunks(jnp.sin, x, chunk))(jnp.zeros(n))

    long = jaxpr(10, 4)  # two chunks of 4 in a scan, the remainder of 2 vmapped
    scans = [e for e in long.jaxpr.eqns if e.primitive.name == "scan"]
    assert len(scans) == 1 and scans[0].params["length"] == 2
    assert not any(e.primitive.name == "scan" for e in jaxpr(3, 4).jaxpr.eqns)
