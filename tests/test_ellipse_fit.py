"""Tests for jaxneedle.geometry.ellipse_fit against float64 NumPy and OpenCV oracles."""

from __future__ import annotations

import functools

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

# Every test runs its point sets through ONE compiled, vmapped value-and-gradient
# function per fit and dtype, padded to (B_PAD, K_PAD) with invalid garbage rows: few
# compilations (the costly part on 2 shared cores), and padding is exercised throughout.
B_PAD, K_PAD = 32, 64
_COMPILED = {}


def _loss(fn, px, valid):
    fits = jax.vmap(fn)(px, valid)
    e = fits.ellipse
    per_set = e.center_px @ jnp.asarray([0.3, -0.7], px.dtype) + jnp.sum(e.semi_axes_px, -1)
    return jnp.sum(per_set + e.angle_rad), fits


def _compiled(name):
    if name not in _COMPILED:
        fn = {
            "direct": fit_ellipse_direct,
            "fitzgibbon": fit_ellipse_fitzgibbon,
            "pixel_origin": functools.partial(fit_ellipse_direct, constant_at="pixel_origin"),
        }[name]
        _COMPILED[name] = jax.jit(jax.value_and_grad(functools.partial(_loss, fn), has_aux=True))
    return _COMPILED[name]


def pad_batch(sets, dtype, fill=1e4):
    """List of (pts (K, 2), valid (K,)) -> padded (B_PAD, K_PAD, 2), (B_PAD, K_PAD)."""
    assert len(sets) <= B_PAD
    px = np.full((B_PAD, K_PAD, 2), fill)
    valid = np.zeros((B_PAD, K_PAD), bool)
    for i, (pts, ok) in enumerate(sets):
        px[i, : len(pts)] = pts
        valid[i, : len(pts)] = ok
    return jnp.asarray(px, dtype), jnp.asarray(valid)


def fit_batch(name, sets, dtype=jnp.float64, fill=1e4):
    """Fit every set; returns the per-set fits (NumPy) and d loss / d px (B_PAD, K_PAD, 2)."""
    px, valid = pad_batch(sets, dtype, fill)
    (_, fits), grads = _compiled(name)(px, valid)
    assert fits.conic.dtype == dtype
    fits = jax.tree_util.tree_map(np.asarray, fits)
    per_set = [jax.tree_util.tree_map(lambda leaf, i=i: leaf[i], fits) for i in range(len(sets))]
    return per_set, np.asarray(grads)


def all_valid(pts):
    return pts, np.ones(len(pts), bool)


# ---------------------------------------------------------------- NumPy references


def ellipse_points(center, semi_axes, angle, t):
    """Points of ellipses (float64 NumPy): centre (..., 2), semi-axes (..., 2), angle (...),
    parameters t (..., K) -> (..., K, 2)."""
    center, semi_axes = np.asarray(center, float), np.asarray(semi_axes, float)
    angle = np.asarray(angle, float)[..., None]
    ca, sa = np.cos(angle), np.sin(angle)
    x = semi_axes[..., :1] * np.cos(t)
    y = semi_axes[..., 1:] * np.sin(t)
    return np.stack([center[..., :1] + ca * x - sa * y, center[..., 1:] + sa * x + ca * y], axis=-1)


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
    return all(bool(np.all(np.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves(fit))


# ---------------------------------------------------------------- direct fit


def test_direct_five_exact_points_recovers_ellipse(x64):
    rng = np.random.default_rng(0)
    n = B_PAD
    centers, semis, angles = random_ellipses(rng, n)
    t = rng.uniform(0.0, 2 * np.pi, size=(n, 1)) + np.linspace(0.0, 1.0, 5) * rng.uniform(
        2.4, 2 * np.pi - 0.3, (n, 1)
    )
    pts = ellipse_points(centers, semis, angles, t)
    fits, _ = fit_batch("direct", [all_valid(p) for p in pts])
    for i, fit_i in enumerate(fits):
        assert int(fit_i.status) == STATUS_OK
        assert_fit_matches(fit_i, centers[i], semis[i], angles[i], 1e-6, 1e-8)
        # Independent float64 NumPy solve of the paper's 5x5 system in pixels.
        ref_c, ref_s, ref_a = np_conic_params(paper_solve_np(pts[i]))
        assert_fit_matches(fit_i, ref_c, ref_s, ref_a, 1e-6, 1e-8)
        # The returned pixel conic is normalised and vanishes on the points.
        conic = fit_i.conic
        assert np.isclose(np.linalg.norm(conic), 1.0) and conic[0, 0] + conic[1, 1] > 0
        assert_fit_matches(fit_i, *np_conic_params(conic), 1e-6, 1e-8)


def test_direct_least_squares_matches_numpy(x64):
    """More than 5 noisy points: both constraint choices against float64 NumPy lstsq."""
    rng = np.random.default_rng(1)
    sets = []
    for _ in range(10):
        center, semi, angle = (x[0] for x in random_ellipses(rng, 1))
        pts = ellipse_points(center, semi, angle, rng.uniform(0.0, 2 * np.pi, 30))
        pts = pts + rng.normal(0.0, 0.5, (30, 2))
        valid = np.ones(30, bool)
        valid[[3, 17]] = False  # masked rows must not count ...
        pts[~valid] = -3e3  # ... whatever their value
        sets.append((pts, valid))
    fits_px, _ = fit_batch("pixel_origin", sets)
    fits_c, _ = fit_batch("direct", sets)
    for (pts, valid), fit_px, fit_c in zip(sets, fits_px, fits_c, strict=True):
        good = pts[valid]
        assert int(fit_px.status) == STATUS_OK and int(fit_c.status) == STATUS_OK
        assert_fit_matches(fit_px, *np_conic_params(paper_solve_np(good)), 1e-6, 1e-8)
        # "centroid": the same least squares in Hartley-normalised coordinates.
        mean = good.mean(0)
        scale = np.sqrt(2) / np.linalg.norm(good - mean, axis=1).mean()
        conic_n = paper_solve_np((good - mean) * scale)
        h = np.array([[scale, 0, -scale * mean[0]], [0, scale, -scale * mean[1]], [0, 0, 1]])
        assert_fit_matches(fit_c, *np_conic_params(h.T @ conic_n @ h), 1e-6, 1e-8)


def _bad_sets(rng):
    """good, hyperbola, 4 valid, none valid, collinear, repeated point."""
    good = ellipse_points([900.0, 700.0], [40.0, 20.0], 0.4, rng.uniform(0, 6.28, 12))
    # 5 points on the hyperbola x^2/9 - y^2/4 = 1 (both branches), scaled and shifted.
    s = np.array([-1.0, -0.3, 0.5, 1.2, 0.8])
    branch = np.array([1, 1, 1, -1, -1])
    hyper = np.stack([branch * 3 * np.cosh(s), 2 * np.sinh(s)], -1) * 10 + [400.0, 300.0]
    line = np.stack([np.linspace(0, 100, 7), 2 * np.linspace(0, 100, 7) + 5], -1)
    return [
        all_valid(good),
        all_valid(hyper),
        (good, np.arange(12) < 4),
        (good, np.zeros(12, bool)),
        all_valid(line),
        all_valid(np.full((7, 2), 321.0)),
    ]


EXPECTED_STATUS = {
    "direct": [
        STATUS_OK,
        STATUS_NOT_ELLIPSE,
        STATUS_TOO_FEW_POINTS,
        STATUS_TOO_FEW_POINTS,
        STATUS_DEGENERATE,
        STATUS_DEGENERATE,
    ],
    "fitzgibbon": [
        STATUS_OK,
        STATUS_OK,
        STATUS_TOO_FEW_POINTS,
        STATUS_TOO_FEW_POINTS,
        STATUS_DEGENERATE,
        STATUS_DEGENERATE,
    ],
}  # fmt: skip  (Fitzgibbon never returns a hyperbola)


@pytest.mark.parametrize("name", ["direct", "fitzgibbon"])
def test_status_codes_float64(x64, name):
    fits, grads = fit_batch(name, _bad_sets(np.random.default_rng(2)))
    assert [int(f.status) for f in fits] == EXPECTED_STATUS[name]
    assert all(all_finite(f) for f in fits) and np.all(np.isfinite(grads))


@pytest.mark.parametrize("name", ["direct", "fitzgibbon"])
def test_no_nan_float32_mixed_batch_with_nan_padding(name):
    """float32, jit + vmap + grad, a batch mixing good and bad sets, NaN in invalid rows."""
    fits, grads = fit_batch(name, _bad_sets(np.random.default_rng(2)), jnp.float32, np.nan)
    assert [int(f.status) for f in fits] == EXPECTED_STATUS[name]
    assert all(all_finite(f) for f in fits)
    assert np.all(np.isfinite(grads))  # also for the degenerate members


def test_static_k_below_five_is_padded():
    pts = np.array([[1.0, 2.0], [3.0, 1.0], [2.0, 5.0]])
    fit = jax.jit(fit_ellipse_direct)(jnp.asarray(pts), jnp.ones(3, bool))
    assert int(fit.status) == STATUS_TOO_FEW_POINTS
    assert all_finite(jax.tree_util.tree_map(np.asarray, fit))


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


@pytest.mark.parametrize("name", ["direct", "fitzgibbon"])
def test_fits_agree_with_opencv_on_projected_circles(x64, name):
    pts = _projected_circles(np.random.default_rng(3), 20, 60)
    fits, _ = fit_batch(name, [all_valid(p) for p in pts])
    for p, fit_i in zip(pts, fits, strict=True):
        assert int(fit_i.status) == STATUS_OK
        for oracle in (cv2.fitEllipse, cv2.fitEllipseDirect):
            assert_fit_matches(fit_i, *cv2_params(oracle(p.astype(np.float32))), 1e-3, 1e-4)


def test_fitzgibbon_matches_opencv_direct_on_noisy_arcs(x64):
    """Noisy short arcs: the ellipse-specific fit is cv2.fitEllipseDirect's problem."""
    rng = np.random.default_rng(4)
    centers, semis, angles = random_ellipses(rng, 30)
    t = rng.uniform(0.0, 2.4, (30, 15))
    pts = ellipse_points(centers, semis, angles, t) + rng.normal(0.0, 1.0, (30, 15, 2))
    pts = pts.astype(np.float32).astype(np.float64)
    fits, _ = fit_batch("fitzgibbon", [all_valid(p) for p in pts])
    for p, fit_i in zip(pts, fits, strict=True):
        assert int(fit_i.status) == STATUS_OK
        ref = cv2_params(cv2.fitEllipseDirect(p.astype(np.float32)))
        tol = 1e-4 * max(1.0, ref[1][0])  # OpenCV's own float rounding
        assert_fit_matches(fit_i, *ref, tol, 1e-4)


# ---------------------------------------------------------------- float32, gradients


@pytest.mark.parametrize("name", ["direct", "fitzgibbon"])
def test_float32_large_pixel_coordinates(name):
    """Hartley normalisation keeps float32 accurate at pixels ~1000-2000."""
    rng = np.random.default_rng(5)
    centers, semis, angles = random_ellipses(rng, B_PAD, (1000.0, 2000.0))
    pts = ellipse_points(centers, semis, angles, rng.uniform(0.0, 2 * np.pi, (B_PAD, 50)))
    fits, _ = fit_batch(name, [all_valid(p) for p in pts], jnp.float32)
    for i, fit_i in enumerate(fits):
        assert int(fit_i.status) == STATUS_OK
        # Inputs rounded to float32 carry ~1e-4 px of error already.
        assert_fit_matches(fit_i, centers[i], semis[i], angles[i], 2e-3, 2e-4)


def test_float32_five_points_match_float64_of_same_inputs():
    """The 5-point direct fit in float32 vs a float64 solve of identical (float32) inputs."""
    rng = np.random.default_rng(6)
    centers, semis, angles = random_ellipses(rng, B_PAD, (1000.0, 2000.0))
    t = np.sort(rng.uniform(0.0, 4.0, (B_PAD, 5)), axis=1)
    pts32 = ellipse_points(centers, semis, angles, t).astype(np.float32)
    fits, _ = fit_batch("direct", [all_valid(p) for p in pts32], jnp.float32)
    checked = 0
    for p, fit_i in zip(pts32, fits, strict=True):
        ref = np_conic_params(paper_solve_np(p.astype(np.float64)))
        if int(fit_i.status) != STATUS_OK or ref[1][1] < 0.05 * ref[1][0]:
            continue  # float32 cannot resolve such thin fits from 5 short-arc points
        # 5 points on a short arc amplify the ~1e-4 px input rounding ~100x.
        assert_fit_matches(fit_i, *ref, 2e-3 * ref[1][0], 1e-2)
        checked += 1
    assert checked >= 0.9 * B_PAD


@pytest.mark.parametrize("name", ["direct", "fitzgibbon"])
def test_gradients_match_finite_differences(x64, name):
    rng = np.random.default_rng(7)
    t = rng.uniform(0.0, 3.0, 9)
    pts = ellipse_points([600.0, 400.0], [50.0, 20.0], 0.6, t) + rng.normal(0, 0.5, (9, 2))
    sets = [all_valid(pts)]
    _, grads = fit_batch(name, sets)
    assert np.all(np.isfinite(grads))
    assert np.all(grads[1:] == 0.0) and np.all(grads[0, 9:] == 0.0)  # padding: no gradient
    px, valid = pad_batch(sets, jnp.float64)
    h = 1e-5
    for idx in [(0, 0), (3, 1), (8, 0)]:
        dp = np.zeros(px.shape)
        dp[(0, *idx)] = h
        plus = _compiled(name)(px + dp, valid)[0][0]
        minus = _compiled(name)(px - dp, valid)[0][0]
        fd = (plus - minus) / (2 * h)
        np.testing.assert_allclose(grads[(0, *idx)], float(fd), rtol=1e-5, atol=1e-7)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="px"):
        fit_ellipse_direct(jnp.zeros((5, 3)), jnp.ones(5, bool))
    with pytest.raises(ValueError, match="valid"):
        fit_ellipse_fitzgibbon(jnp.zeros((5, 2)), jnp.ones(4, bool))
    with pytest.raises(ValueError, match="constant_at"):
        fit_ellipse_direct(jnp.zeros((5, 2)), jnp.ones(5, bool), "origin")
