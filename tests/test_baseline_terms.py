"""The EP term's covariance (derived from the pixel noise) and the FPS registration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxneedle.geometry import ellipse_fit
from jaxneedle.observations import default_obs_params, ep
from jaxneedle.types import Frame


def _arc_points(t):
    """Five points (float64 NumPy) on a 40 x 25 px ellipse at (128, 120), 0.4 rad."""
    c, s = np.cos(0.4), np.sin(0.4)
    x, y = 40.0 * np.cos(t), 25.0 * np.sin(t)
    return np.stack([128.0 + c * x - s * y, 120.0 + s * x + c * y], axis=-1)


def _fit_np_vector(pts):
    fit = ellipse_fit.fit_ellipse_direct(jnp.asarray(pts), jnp.ones(len(pts), bool))
    return np.asarray(ep._as_vector(fit.ellipse))


def test_fit_covariance_is_sigma_squared_j_jt_with_a_finite_difference_jacobian(x64):
    pts = _arc_points(np.linspace(0.2, 2.4, 5))
    cov = np.asarray(
        ep.fit_covariance(jnp.asarray(pts), jnp.ones(5, bool), jnp.asarray(0.7), jnp.zeros(5))
    )
    jac = np.empty((5, 10))
    h = 1e-5
    for i in range(10):
        d = np.zeros(10)
        d[i] = h
        plus = _fit_np_vector(pts + d.reshape(5, 2))
        minus = _fit_np_vector(pts - d.reshape(5, 2))
        jac[:, i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(cov, 0.49 * jac @ jac.T, rtol=1e-5, atol=1e-9)


def test_invalid_points_do_not_enter_the_covariance(x64):
    pts = _arc_points(np.linspace(0.2, 2.4, 6))
    valid = jnp.asarray([True] * 5 + [False])
    garbage = pts.copy()
    garbage[5] = (1e4, -3e3)
    got = ep.fit_covariance(jnp.asarray(garbage), valid, jnp.asarray(1.0), jnp.zeros(5))
    want = ep.fit_covariance(
        jnp.asarray(pts[:5]), jnp.ones(5, bool), jnp.asarray(1.0), jnp.zeros(5)
    )
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9)


def test_whitened_fit_error_is_chi_squared_with_five_dof(x64):
    """Monte Carlo: at small pixel noise the whitened error of the 5-point fit has the
    chi-squared(5) mean (5) within 4 standard errors."""
    rng = np.random.default_rng(0)
    sigma = 0.02
    truth = _arc_points(np.linspace(0.2, 2.4, 5))
    want = _fit_np_vector(truth)
    params = default_obs_params(1, sigma, ep_std=(1e-6,) * 5, dtype=jnp.float64)
    draws = 2000
    noisy = truth[None] + sigma * rng.standard_normal((draws, 5, 2))

    def one(px):
        frame = Frame(
            tail_px=px[None, 0],
            tail_valid=jnp.ones(1, bool),
            tip_px=px[None, 1],
            tip_valid=jnp.ones(1, bool),
            body_px=px[None, 2:],
            body_valid=jnp.ones((1, 3), bool),
            action=jnp.zeros(6),
            image=jnp.zeros((1, 1, 1)),
        )
        feats = ep.prepare_ep(frame, params)
        res = feats.params[0] - jnp.asarray(want)
        res = res.at[4].set(ep.wrap_half_pi(res[4]))
        return jnp.sum((feats.whitening[0] @ res) ** 2), feats.ok[0]

    # In chunks of 250 draws: one call over all 2000 hits jaxlib 0.10's batched-LAPACK
    # deadlock on a 2-thread pool (two large batched triangular solves at once).
    chi2, ok = jax.jit(lambda x: jax.lax.map(one, x, batch_size=250))(jnp.asarray(noisy))
    assert bool(jnp.all(ok))
    chi2 = np.asarray(chi2)
    assert abs(chi2.mean() - 5.0) < 4.0 * np.sqrt(10.0 / draws), chi2.mean()
    # The unwhitened errors are far larger than any fixed few-pixel std would allow for
    # a short arc: the covariance carries the arc's geometry.
    short = _arc_points(np.linspace(0.2, 1.0, 5))
    cov_short = ep.fit_covariance(jnp.asarray(short), jnp.ones(5, bool), 1.0, jnp.zeros(5))
    cov_long = ep.fit_covariance(jnp.asarray(truth), jnp.ones(5, bool), 1.0, jnp.zeros(5))
    assert float(cov_short[2, 2]) > 10.0 * float(cov_long[2, 2])


def test_fps_orders_body_points_from_the_tail_and_spaces_the_valid_ones():
    from jaxneedle.observations import fps

    tail = jnp.asarray([[0.0, 0.0], [5.0, 5.0]])
    body = jnp.asarray(
        [[[30.0, 0.0], [10.0, 0.0], [20.0, 0.0]], [[9.0, 9.0], [7.0, 7.0], [1e3, 1e3]]]
    )
    valid = jnp.asarray([[True, True, True], [True, True, False]])
    px, ok = fps.order_along_arc(body, valid, tail, jnp.asarray([True, True]))
    np.testing.assert_array_equal(np.asarray(px[0, :, 0]), [10.0, 20.0, 30.0])
    np.testing.assert_array_equal(np.asarray(px[1, :2]), [[7.0, 7.0], [9.0, 9.0]])
    np.testing.assert_array_equal(np.asarray(ok), [[True] * 3, [True, True, False]])
    arc = 3.0
    angles = np.asarray(fps.registered_angles(ok, arc))
    np.testing.assert_allclose(angles[0], [0.75, 1.5, 2.25])
    np.testing.assert_allclose(angles[1, :2], [1.0, 2.0])  # two valid points: thirds
    # Without a tail the detector's order is kept.
    px2, _ = fps.order_along_arc(body, valid, tail, jnp.asarray([False, True]))
    np.testing.assert_array_equal(np.asarray(px2[0]), np.asarray(body[0]))
