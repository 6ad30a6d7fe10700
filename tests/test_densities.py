"""The outlier mixture ``densities.with_outliers`` against float64 NumPy: its value and
its derivative in the outlier probability, including eps = 0 and far outliers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxneedle.observations import densities


def _np_mix(a, p, b):
    """log((1 - p) e^a + p e^b) and its p-derivative, float64."""
    with np.errstate(divide="ignore", over="ignore"):
        value = np.logaddexp(np.log1p(-p) + a, np.log(p) + b)
        return value, np.exp(b - value) - np.exp(a - value)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_value_and_outlier_prob_derivative(dtype, x64):
    a = np.array([-2.0, -2.0, -50.0, -500.0, -5000.0, -3.0, -12.0])  # inlier log-density
    b = np.full_like(a, -11.0)  # a uniform outlier density over the image
    ps = np.array([0.0, 1e-9, 1e-3, 0.05, 0.5, 0.99])
    f = jax.jit(jax.vmap(jax.value_and_grad(densities.with_outliers, argnums=1)))
    for p in ps:
        val, grad = f(jnp.asarray(a, dtype), jnp.full(a.shape, p, dtype), jnp.asarray(b, dtype))
        want_val, want_grad = _np_mix(a, p, b)
        rtol = 1e-5 if dtype == jnp.float32 else 1e-12
        np.testing.assert_allclose(np.asarray(val), want_val, rtol=rtol, atol=rtol)
        d = b - a
        finite = d <= 80.0  # beyond, the true derivative at p = 0 exceeds e^80
        if p == 0.0:
            assert np.all(np.isfinite(np.asarray(grad)))
            np.testing.assert_allclose(np.asarray(grad)[finite], want_grad[finite], rtol=rtol)
        else:
            np.testing.assert_allclose(
                np.asarray(grad), want_grad, rtol=1e-4 if rtol > 1e-6 else 1e-9
            )


def test_derivative_matches_central_differences(x64):
    a, b = jnp.float64(-4.0), jnp.float64(-11.0)
    g = jax.grad(densities.with_outliers, argnums=1)
    for p in (0.01, 0.2, 0.7):
        h = 1e-6
        fd = (densities.with_outliers(a, p + h, b) - densities.with_outliers(a, p - h, b)) / (2 * h)
        assert float(g(a, jnp.float64(p), b)) == pytest.approx(float(fd), rel=1e-7)
