"""Tests for jaxneedle.geometry.ellipse_fit against float64 NumPy and OpenCV oracles."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxneedle.geometry.ellipse_fit import (
    STATUS_DEGENERATE,
    STATUS_NOT_ELLIPSE,
    STATUS_OK,
    STATUS_TOO_FEW_POINTS,
    EllipseFit,
    fit_ellipse_direct,
    fit_ellipse_fitzgibbon,
)


@pytest.fixture
def x64():
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)


# One compiled version per fit (eager dispatch of many small ops is slow on 2 cores).
direct = jax.jit(fit_ellipse_direct, static_argnames="constant_at")
fitzgibbon = jax.jit(fit_ellipse_fitzgibbon)


# ---------------------------------------------------------------- NumPy references


def ellipse_points(center, semi_axes, angle, t):
    """Points of an ellipse (float64 NumPy) at parameters t."""
    ca, sa = np.cos(angle), np.sin(angle)
    x = semi_axes[0] * np.cos(t)
    y = semi_axes[1] * np.sin(t)
    return np.stack([center[0] + ca * x - sa * y, center[1] + sa * x + ca * y], axis=-1)


def np_conic_params(conic):
    """(centre, (major, minor), major-axis angle) of a real-ellipse conic (float64)."""
    conic = np.asarray(conic, np.float64)
    a2 = conic[:2, :2]
    center = -np.linalg.solve(a2, conic[:2, 2])
    f0 = conic[2, 2] + conic[:2, 2] @ center
    lam, vec = np.linalg.eigh(a2)
    if lam[0] < 0:  # sign such that A2 is positive definite
        lam, f0 = -lam[::-1], -f0
        vec = vec[:, ::-1]
    semi = np.sqrt(-f0 / lam)  # lam ascending: first is the major axis
    angle = np.arctan2(vec[1, 0], vec[0, 0])
    return center, semi, wrap_half_pi(angle)


def wrap_half_pi(angle):
    return (np.asarray(angle) + np.pi / 2) % np.pi - np.pi / 2


def angle_diff(a, b):
    d = np.abs(wrap_half_pi(np.asarray(a) - np.asarray(b)))
    return np.minimum(d, np.pi - d)


def paper_solve_np(px):
    """The paper's D [a b c d e]^T = -1 in PIXELS (float64 lstsq; exact for 5 points)."""
    x, y = px[:, 0], px[:, 1]
    design = np.stack([x * x, 2 * x * y, y * y, 2 * x, 2 * y], axis=-1)
    a, b, c, d, e = np.linalg.lstsq(design, -np.ones(len(px)), rcond=None)[0]
    return np.array([[a, b, d], [b, c, e], [d, e, 1.0]])


def cv2_params(result):
    """OpenCV ((cx, cy), (w, h), angle_deg) -> centre, (major, minor) semi-axes, angle."""
    (cx, cy), (w, h), ang = result
    ang = np.deg2rad(ang)
    if w <= h:  # the angle is the direction of the first (minor) axis
        major, minor, angle = h / 2, w / 2, ang + np.pi / 2
    else:
        major, minor, angle = w / 2, h / 2, ang
    return np.array([cx, cy]), np.array([major, minor]), wrap_half_pi(angle)


def random_ellipses(rng, n, center_range=(200.0, 1800.0)):
    centers = rng.uniform(*center_range, size=(n, 2))
    major = rng.uniform(15.0, 80.0, size=n)
    minor = major * rng.uniform(0.25, 0.9, size=n)
    angles = rng.uniform(-np.pi / 2, np.pi / 2, size=n)
    return centers, np.stack([major, minor], -1), angles


def assert_fit_matches(fit, center, semi, angle, tol_px, tol_rad):
    np.testing.assert_allclose(np.asarray(fit.ellipse.center_px), center, atol=tol_px)
    np.testing.assert_allclose(np.asarray(fit.ellipse.semi_axes_px), semi, atol=tol_px)
    assert np.all(angle_diff(np.asarray(fit.ellipse.angle_rad), angle) < tol_rad)


def all_finite(fit: EllipseFit) -> bool:
    return all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves(fit))


# ---------------------------------------------------------------- direct fit


def test_direct_five_exact_points_recovers_ellipse(x64):
    rng = np.random.default_rng(0)
    n = 64
    centers, semis, angles = random_ellipses(rng, n)
    t = np.sort(rng.uniform(0.0, 2 * np.pi, size=(n, 5)), axis=1)
    t[:, 1:] = t[:, :1] + np.linspace(0.0, 1.0, 5)[1:] * rng.uniform(2.4, 2 * np.pi, (n, 1))
    pts = np.stack([ellipse_points(c, s, a, tt) for c, s, a, tt in zip(centers, semis, angles, t)])
    fits = jax.jit(jax.vmap(fit_ellipse_direct))(jnp.asarray(pts), jnp.ones((n, 5), bool))
    assert np.all(np.asarray(fits.status) == STATUS_OK)
    for i in range(n):
        fit_i = jax.tree_util.tree_map(lambda leaf, i=i: leaf[i], fits)
        assert_fit_matches(fit_i, centers[i], semis[i], angles[i], 1e-6, 1e-8)
        # Independent float64 NumPy solve of the paper's 5x5 system in pixels.
        ref_c, ref_s, ref_a = np_conic_params(paper_solve_np(pts[i]))
        assert_fit_matches(fit_i, ref_c, ref_s, ref_a, 1e-6, 1e-8)
        # The returned pixel conic is normalised and vanishes on the points.
        conic = np.asarray(fit_i.conic)
        assert np.isclose(np.linalg.norm(conic), 1.0) and conic[0, 0] + conic[1, 1] > 0
        assert_fit_matches(fit_i, *np_conic_params(conic), 1e-6, 1e-8)


def test_direct_least_squares_matches_numpy(x64):
    """More than 5 noisy points: both constraint choices against float64 NumPy lstsq."""
    rng = np.random.default_rng(1)
    for _ in range(10):
        center, semi, angle = (x[0] for x in random_ellipses(rng, 1))
        t = rng.uniform(0.0, 2 * np.pi, 30)
        pts = ellipse_points(center, semi, angle, t) + rng.normal(0.0, 0.5, (30, 2))
        valid = np.ones(30, bool)
        valid[[3, 17]] = False  # masked rows must not count
        pts[~valid] = 1e4  # ... whatever their value
        good = pts[valid]

        fit_px = direct(jnp.asarray(pts), jnp.asarray(valid), constant_at="pixel_origin")
        assert int(fit_px.status) == STATUS_OK
        assert_fit_matches(fit_px, *np_conic_params(paper_solve_np(good)), 1e-6, 1e-8)

        # "centroid": the same least squares in Hartley-normalised coordinates.
        mean = good.mean(0)
        scale = np.sqrt(2) / np.linalg.norm(good - mean, axis=1).mean()
        conic_n = paper_solve_np((good - mean) * scale)
        h = np.array([[scale, 0, -scale * mean[0]], [0, scale, -scale * mean[1]], [0, 0, 1]])
        fit_c = direct(jnp.asarray(pts), jnp.asarray(valid))
        assert int(fit_c.status) == STATUS_OK
        assert_fit_matches(fit_c, *np_conic_params(h.T @ conic_n @ h), 1e-6, 1e-8)


def test_direct_hyperbola_and_too_few_points(x64):
    def padded(p, valid=None, k=8):
        """Pad to k rows with invalid garbage (one compiled shape for all cases)."""
        valid = np.ones(len(p), bool) if valid is None else np.asarray(valid)
        out = np.full((k, 2), 7e3)
        out[: len(p)] = p
        return jnp.asarray(out), jnp.asarray(np.concatenate([valid, np.zeros(k - len(p), bool)]))

    # 5 points on the hyperbola x^2/9 - y^2/4 = 1 (both branches), scaled and shifted.
    s = np.array([-1.0, -0.3, 0.5, 1.2, 0.8])
    branch = np.array([1, 1, 1, -1, -1])
    pts = np.stack([branch * 3 * np.cosh(s), 2 * np.sinh(s)], -1) * 10 + [400.0, 300.0]
    fit = direct(*padded(pts))
    assert int(fit.status) == STATUS_NOT_ELLIPSE and all_finite(fit)
    # Fitzgibbon never returns a hyperbola.
    fz = fitzgibbon(*padded(pts))
    assert int(fz.status) == STATUS_OK
    line = np.stack([np.linspace(0, 100, 7), 2 * np.linspace(0, 100, 7) + 5], -1)
    for fn in (direct, fitzgibbon):
        # Fewer than 5 valid points.
        few = fn(*padded(pts, [True, True, False, True, True]))
        assert int(few.status) == STATUS_TOO_FEW_POINTS and all_finite(few)
        none = fn(*padded(pts, np.zeros(5, bool)))
        assert int(none.status) == STATUS_TOO_FEW_POINTS and all_finite(none)
        # Collinear points: degenerate.
        deg = fn(*padded(line))
        assert int(deg.status) == STATUS_DEGENERATE and all_finite(deg)
    # A static K < 5 is padded internally.
    tiny = direct(jnp.asarray(pts[:3]), jnp.ones(3, bool))
    assert int(tiny.status) == STATUS_TOO_FEW_POINTS and all_finite(tiny)


def test_no_nan_under_vmap_mixed_batch():
    """float32, jit + vmap, a batch mixing good, hyperbolic, sparse, collinear, empty sets."""
    rng = np.random.default_rng(2)
    k = 12
    good = ellipse_points([900.0, 700.0], [40.0, 20.0], 0.4, rng.uniform(0, 6.28, k))
    s = np.linspace(-1.0, 1.0, k)
    hyper = np.stack([np.where(s > 0.3, -1, 1) * 30 * np.cosh(s), 20 * np.sinh(s)], -1) + 500
    line = np.stack([np.linspace(0, 100, k), np.linspace(0, 50, k)], -1)
    same = np.full((k, 2), 321.0)
    pts = np.stack([good, hyper, good, line, same, np.zeros((k, 2)), np.full((k, 2), np.nan)])
    valid = np.ones((7, k), bool)
    valid[2, 4:] = False  # 4 valid points
    valid[5] = False
    valid[6] = False  # NaN pixels, all invalid
    for fn in (fit_ellipse_direct, fit_ellipse_fitzgibbon):
        fits = jax.jit(jax.vmap(fn))(jnp.asarray(pts, jnp.float32), jnp.asarray(valid))
        assert all_finite(fits)
        status = np.asarray(fits.status)
        assert status[0] == STATUS_OK
        assert status[1] == (STATUS_NOT_ELLIPSE if fn is fit_ellipse_direct else STATUS_OK)
        assert status[2] == STATUS_TOO_FEW_POINTS
        assert status[3] == STATUS_DEGENERATE and status[4] == STATUS_DEGENERATE
        assert status[5] == STATUS_TOO_FEW_POINTS and status[6] == STATUS_TOO_FEW_POINTS
        # Gradients stay finite for every member of the mixed batch.
        grads = jax.jit(
            jax.grad(
                lambda p, fn=fn: jnp.sum(jax.vmap(fn)(p, jnp.asarray(valid)).ellipse.center_px)
            )
        )(jnp.asarray(np.nan_to_num(pts), jnp.float32))
        assert bool(jnp.all(jnp.isfinite(grads)))


# ---------------------------------------------------------------- against OpenCV


def _projected_circles(rng, n, num_points):
    """Noise-free pixels of full circles seen by a pinhole camera (float64 NumPy)."""
    k = np.array([[1400.0, 0.0, 960.0], [0.0, 1400.0, 540.0], [0.0, 0.0, 1.0]])
    out = []
    for _ in range(n):
        tilt = rng.uniform(np.deg2rad(20), np.deg2rad(70))
        az = rng.uniform(0, 2 * np.pi)
        normal = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
        e1 = np.cross(normal, [0.3, 0.5, 0.8])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        center = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.01), 0.1])
        r = rng.uniform(0.004, 0.01)
        t = np.linspace(0.0, 2 * np.pi, num_points, endpoint=False)
        p = center + r * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
        uvw = p @ k.T
        out.append(uvw[:, :2] / uvw[:, 2:])
    return np.stack(out)


def test_fits_agree_with_opencv_on_projected_circles(x64):
    rng = np.random.default_rng(3)
    pts = _projected_circles(rng, 20, 64)
    valid = jnp.ones(pts.shape[:2], bool)
    for fn in (fit_ellipse_direct, fit_ellipse_fitzgibbon):
        fits = jax.jit(jax.vmap(fn))(jnp.asarray(pts), valid)
        assert np.all(np.asarray(fits.status) == STATUS_OK)
        for i in range(len(pts)):
            fit_i = jax.tree_util.tree_map(lambda leaf, i=i: leaf[i], fits)
            for oracle in (cv2.fitEllipse, cv2.fitEllipseDirect):
                ref = cv2_params(oracle(pts[i].astype(np.float32)))
                assert_fit_matches(fit_i, *ref, 1e-3, 1e-4)


def test_fitzgibbon_matches_opencv_direct_on_noisy_arcs(x64):
    """Noisy short arcs: the ellipse-specific fit is cv2.fitEllipseDirect's problem."""
    rng = np.random.default_rng(4)
    centers, semis, angles = random_ellipses(rng, 30)
    for c, s, a in zip(centers, semis, angles):
        t = rng.uniform(0.0, 2.4, 15)
        pts = ellipse_points(c, s, a, t) + rng.normal(0.0, 1.0, (15, 2))
        pts = pts.astype(np.float32).astype(np.float64)
        fit = fitzgibbon(jnp.asarray(pts), jnp.ones(15, bool))
        assert int(fit.status) == STATUS_OK
        ref = cv2_params(cv2.fitEllipseDirect(pts.astype(np.float32)))
        tol = 1e-4 * max(1.0, ref[1][0])  # OpenCV's own float rounding
        assert_fit_matches(fit, *ref, tol, 1e-4)


# ---------------------------------------------------------------- float32, gradients


@pytest.mark.parametrize("fn", [fit_ellipse_direct, fit_ellipse_fitzgibbon])
def test_float32_large_pixel_coordinates(fn):
    """Hartley normalisation keeps float32 accurate at pixels ~1000-2000."""
    rng = np.random.default_rng(5)
    centers, semis, angles = random_ellipses(rng, 32, (1000.0, 2000.0))
    t = rng.uniform(0.0, 2 * np.pi, (32, 50))
    pts = np.stack([ellipse_points(c, s, a, tt) for c, s, a, tt in zip(centers, semis, angles, t)])
    fits = jax.jit(jax.vmap(fn))(jnp.asarray(pts, jnp.float32), jnp.ones((32, 50), bool))
    assert fits.conic.dtype == jnp.float32
    assert np.all(np.asarray(fits.status) == STATUS_OK)
    for i in range(32):
        fit_i = jax.tree_util.tree_map(lambda leaf, i=i: leaf[i], fits)
        # Inputs rounded to float32 carry ~1e-4 px of error already.
        assert_fit_matches(fit_i, centers[i], semis[i], angles[i], 2e-3, 2e-4)


def test_float32_five_points_match_float64_of_same_inputs():
    """The 5-point direct fit in float32 vs float64 on identical (float32) inputs."""
    rng = np.random.default_rng(6)
    centers, semis, angles = random_ellipses(rng, 32, (1000.0, 2000.0))
    t = np.sort(rng.uniform(0.0, 4.0, (32, 5)), axis=1)
    pts = np.stack([ellipse_points(c, s, a, tt) for c, s, a, tt in zip(centers, semis, angles, t)])
    pts32 = pts.astype(np.float32)
    fits = jax.jit(jax.vmap(fit_ellipse_direct))(jnp.asarray(pts32), jnp.ones((32, 5), bool))
    for i in range(32):
        if int(fits.status[i]) != STATUS_OK:
            continue
        ref = np_conic_params(paper_solve_np(pts32[i].astype(np.float64)))
        fit_i = jax.tree_util.tree_map(lambda leaf, i=i: leaf[i], fits)
        tol = 2e-5 * ref[1][0] * 100  # relative to the size; 5-point short arcs amplify
        assert_fit_matches(fit_i, *ref, tol, 1e-2)


@pytest.mark.parametrize("fn", [fit_ellipse_direct, fit_ellipse_fitzgibbon])
def test_gradients_match_finite_differences(x64, fn):
    rng = np.random.default_rng(7)
    t = rng.uniform(0.0, 3.0, 9)
    pts = ellipse_points([600.0, 400.0], [50.0, 20.0], 0.6, t) + rng.normal(0, 0.5, (9, 2))
    valid = jnp.ones(9, bool)

    def scalar(p):
        e = fn(p, valid).ellipse
        return jnp.sum(e.center_px * jnp.array([0.3, -0.7])) + jnp.sum(e.semi_axes_px) + e.angle_rad

    p0 = jnp.asarray(pts)
    grad = np.asarray(jax.jit(jax.grad(scalar))(p0))
    scalar = jax.jit(scalar)
    assert np.all(np.isfinite(grad))
    h = 1e-5
    for idx in [(0, 0), (3, 1), (8, 0)]:
        dp = np.zeros_like(pts)
        dp[idx] = h
        fd = (scalar(p0 + dp) - scalar(p0 - dp)) / (2 * h)
        np.testing.assert_allclose(grad[idx], float(fd), rtol=1e-5, atol=1e-7)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="px"):
        fit_ellipse_direct(jnp.zeros((5, 3)), jnp.ones(5, bool))
    with pytest.raises(ValueError, match="valid"):
        fit_ellipse_fitzgibbon(jnp.zeros((5, 2)), jnp.ones(4, bool))
    with pytest.raises(ValueError, match="constant_at"):
        fit_ellipse_direct(jnp.zeros((5, 2)), jnp.ones(5, bool), "origin")
