"""Tests for jaxneedle.geometry.conic and the per-particle needle view.

Oracles: the inverse form of the circle conic ``K^-T M^-T diag(1, 1, -r^2) M^-1 K^-1``
in float64 NumPy (the library uses the adjugate form), OpenCV's ``fitEllipse`` and
``projectPoints``, closed forms for circles, and brute-force distances to densely
sampled projected arcs.
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxneedle.geometry import camera, conic, so3
from jaxneedle.observations.view import needle_view
from jaxneedle.types import Scene

PI = np.pi


# ---------------------------------------------------------------- random needles


def random_rotations(rng, n):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return np.stack([cv2.Rodrigues(w)[0] for w in axes * rng.uniform(0, PI, size=(n, 1))])


def random_needles(rng, n, image_size=None, min_tilt_cos=0.25):
    """Random cameras and needles seen by them (camera frame), never close to edge-on.

    Returns:
      K (n, 3, 3), R_cam_needle (n, 3, 3), centre (n, 3) m, radius (n,) m, sizes (n, 2).
    """
    sizes = np.array([(256, 256), (640, 480), (1280, 720), (1920, 1080)], dtype=np.float64)
    if image_size is None:
        wh = sizes[rng.integers(0, len(sizes), size=n)]
    else:
        wh = np.tile(np.asarray(image_size, np.float64), (n, 1))
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = wh[:, 0] * rng.uniform(0.5, 1.5, size=n)
    K[:, 1, 1] = K[:, 0, 0] * rng.uniform(0.97, 1.03, size=n)
    K[:, 0, 2] = (wh[:, 0] - 1) / 2 + rng.uniform(-0.05, 0.05, size=n) * wh[:, 0]
    K[:, 1, 2] = (wh[:, 1] - 1) / 2 + rng.uniform(-0.05, 0.05, size=n) * wh[:, 1]
    K[:, 2, 2] = 1.0
    z = rng.uniform(0.06, 0.3, size=n)
    u = rng.uniform(0.2, 0.8, size=n) * wh[:, 0]
    v = rng.uniform(0.2, 0.8, size=n) * wh[:, 1]
    centre = np.stack([(u - K[:, 0, 2]) / K[:, 0, 0] * z, (v - K[:, 1, 2]) / K[:, 1, 1] * z, z], -1)
    R = random_rotations(rng, n)
    view = centre / np.linalg.norm(centre, axis=1, keepdims=True)
    for k in range(n):  # redraw near-edge-on needles (the conic degenerates there)
        while abs(R[k, :, 2] @ view[k]) < min_tilt_cos:
            R[k] = random_rotations(rng, 1)[0]
    radius = rng.uniform(0.005, 0.015, size=n)
    return K, R, centre, radius, wh


def np_needle_px(K, R, centre, radius, angles):
    """Pixels (float64 NumPy) of needle points at ``angles`` (..., P) per case."""
    local = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], -1)
    local = local * radius[:, None, None]
    cam = np.einsum("nij,npj->npi", R, local) + centre[:, None]
    uvw = np.einsum("nij,npj->npi", K, cam)
    return uvw[..., :2] / uvw[..., 2:]


def np_normalize(C):
    C = np.asarray(C, np.float64)
    C = C / np.linalg.norm(C, axis=(-2, -1), keepdims=True)
    return C * np.where(C[..., 0, 0] + C[..., 1, 1] < 0, -1.0, 1.0)[..., None, None]


def np_circle_conic(K, R, centre, radius):
    """The inverse form K^-T M^-T diag(1, 1, -r^2) M^-1 K^-1, normalised (float64)."""
    M = np.stack([R[..., :, 0], R[..., :, 1], centre], axis=-1)
    M_inv = np.linalg.inv(M)
    D = np.zeros(M.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = -(radius**2)
    Cn = np.swapaxes(M_inv, -1, -2) @ D @ M_inv
    K_inv = np.linalg.inv(K)
    return np_normalize(Cn), np_normalize(np.swapaxes(K_inv, -1, -2) @ Cn @ K_inv)


def np_sampson(C, px):
    """Sampson distance f / |grad f| (float64 NumPy) of (..., 2) pixels to conics (3, 3)."""
    h = np.concatenate([px, np.ones(px.shape[:-1] + (1,))], axis=-1)
    Ch = np.einsum("...ij,...pj->...pi", C, h)
    f = np.sum(h * Ch, axis=-1)
    return f / np.linalg.norm(2.0 * Ch[..., :2], axis=-1)


def angle_diff_mod_pi(a, b):
    d = np.mod(np.asarray(a) - np.asarray(b), PI)
    return np.minimum(d, PI - d)


# One compiled version per kernel (vmapped over the random cases).
circle_conic_batch = jax.jit(jax.vmap(conic.circle_conic))
circle_conic_normalized_batch = jax.jit(jax.vmap(conic.circle_conic_normalized))
to_ellipse_batch = jax.jit(jax.vmap(conic.conic_to_ellipse))
to_conic_batch = jax.jit(jax.vmap(conic.ellipse_to_conic))
arc_distance_batch = jax.jit(jax.vmap(conic.arc_distance_px))


@jax.jit
def _sampson_on_samples(R, centre, radius, K, px):
    """Pixel-form and normalised-form Sampson distances of pixels (P, 2) for one needle."""
    C_px = conic.circle_conic(R, centre, radius, K)
    C_n = conic.circle_conic_normalized(R, centre, radius)
    m = camera.normalized_from_pixel(px, K)
    d_px = jax.vmap(conic.sampson_distance, (None, 0))(C_px, px)
    d_n = jax.vmap(conic.sampson_distance_normalized, (None, 0, None))(C_n, m, K)
    return d_px, d_n


sampson_on_samples_batch = jax.jit(jax.vmap(_sampson_on_samples))


# ---------------------------------------------------------------- the circle conic


def test_circle_conic_matches_inverse_form(x64):
    rng = np.random.default_rng(0)
    K, R, centre, radius, _ = random_needles(rng, 300)
    K[:50, 0, 1] = rng.uniform(-3.0, 3.0, size=50)  # some skewed cameras
    want_n, want_px = np_circle_conic(K, R, centre, radius)
    args = (jnp.asarray(R), jnp.asarray(centre), jnp.asarray(radius))
    got_n = np.asarray(circle_conic_normalized_batch(*args))
    got_px = np.asarray(circle_conic_batch(*args, jnp.asarray(K)))
    np.testing.assert_allclose(got_n, want_n, atol=1e-12)
    np.testing.assert_allclose(got_px, want_px, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(got_px, axis=(1, 2)), 1.0, atol=1e-14)
    via = np.asarray(jax.vmap(conic.pixel_conic)(jnp.asarray(got_n), jnp.asarray(K)))
    np.testing.assert_allclose(via, got_px, atol=1e-14)


def test_normalize_conic_is_scale_and_sign_invariant(x64):
    rng = np.random.default_rng(1)
    C = rng.normal(size=(100, 3, 3))
    C = C + np.swapaxes(C, 1, 2)
    scale = rng.uniform(1e-6, 1e6, size=(100, 1, 1)) * rng.choice([-1.0, 1.0], size=(100, 1, 1))
    norm = jax.jit(jax.vmap(conic.normalize_conic))
    got = np.asarray(norm(jnp.asarray(C)))
    np.testing.assert_allclose(got, np_normalize(C), atol=1e-14)
    np.testing.assert_allclose(np.asarray(norm(jnp.asarray(C * scale))), got, atol=1e-13)
    assert np.all(got[:, 0, 0] + got[:, 1, 1] >= 0)
    # The zero matrix stays finite.
    assert np.all(np.isfinite(np.asarray(conic.normalize_conic(jnp.zeros((3, 3))))))


def test_arc_samples_lie_on_the_conic_float64(x64):
    rng = np.random.default_rng(2)
    K, R, centre, radius, _ = random_needles(rng, 500)
    px = np_needle_px(K, R, centre, radius, np.tile(np.linspace(0, 2 * PI, 64), (500, 1)))
    d_px, d_n = sampson_on_samples_batch(*map(jnp.asarray, (R, centre, radius, K, px)))
    assert np.max(np.abs(np.asarray(d_px))) < 1e-4
    assert np.max(np.abs(np.asarray(d_n))) < 1e-4
    # A pixel 1 px off the ellipse along the normal is ~1 px away (not a scale artefact).
    c_px = np.asarray(circle_conic_batch(*map(jnp.asarray, (R, centre, radius, K))))
    h = np.concatenate([px, np.ones(px.shape[:-1] + (1,))], -1)
    grad = np.einsum("nij,npj->npi", c_px, h)[..., :2]
    normal = grad / np.linalg.norm(grad, axis=-1, keepdims=True)
    d_off, _ = sampson_on_samples_batch(*map(jnp.asarray, (R, centre, radius, K, px + normal)))
    np.testing.assert_allclose(np.asarray(d_off), np_sampson(c_px, px + normal), atol=1e-9)
    # (first order: within 50 % everywhere, a few % typically; worst at thin ellipse ends)
    assert np.all(np.abs(np.asarray(d_off) - 1.0) < 0.5)
    assert np.median(np.abs(np.asarray(d_off) - 1.0)) < 0.05


@pytest.mark.parametrize("image_size", [None, (1920, 1080)])
def test_arc_samples_lie_on_the_conic_float32(image_size):
    """float32: via normalised coordinates the samples are within 0.02 px of the conic,
    also on HD images (measured max ~0.008 px; the pixel-form conic in float32 is
    ~10x worse on HD images, which is why the observation models use the normalised
    form)."""
    rng = np.random.default_rng(3)
    K, R, centre, radius, _ = random_needles(rng, 500, image_size=image_size)
    px = np_needle_px(K, R, centre, radius, np.tile(np.linspace(0, 2 * PI, 64), (500, 1)))
    args = [jnp.asarray(a, jnp.float32) for a in (R, centre, radius, K, px)]
    _, d_n = sampson_on_samples_batch(*args)
    assert d_n.dtype == jnp.float32
    assert np.max(np.abs(np.asarray(d_n))) < 0.02


def test_needle_view_matches_opencv_and_the_conic(x64):
    rng = np.random.default_rng(4)
    K = np.array([[[800.0, 0.0, 319.5], [0.0, 805.0, 239.5], [0, 0, 1]]] * 2)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, :3] = cv2.Rodrigues(np.array([0.0, -0.15, 0.02]))[0]
    T[1, :3, 3] = [0.015, 0.0, 0.001]
    scene = Scene(
        intrinsics=jnp.asarray(K),
        extrinsics=jnp.asarray(T),
        image_size=jnp.asarray([[640.0, 480.0]] * 2),
        radius_m=jnp.asarray(0.012),
        arc_rad=jnp.asarray(3 * PI / 4),
    )
    view_fn = jax.jit(needle_view)
    for _ in range(5):
        b = np.array([0.0, 0.0, 0.12]) + rng.uniform(-0.01, 0.01, size=3)
        q = rng.normal(size=3)
        R = cv2.Rodrigues(q)[0]
        view = view_fn(jnp.asarray(b), jnp.asarray(R), scene)
        assert bool(jnp.all(view.in_front))
        local = np.array(
            [[0.012, 0, 0], [0.012 * np.cos(3 * PI / 4), 0.012 * np.sin(3 * PI / 4), 0]]
        )
        for c in range(2):
            want, _ = cv2.projectPoints(local @ R.T + b, T[c, :3, :3], T[c, :3, 3], K[c], None)
            want = want.reshape(2, 2)
            np.testing.assert_allclose(np.asarray(view.tail_px[c]), want[0], atol=1e-9)
            np.testing.assert_allclose(np.asarray(view.tip_px[c]), want[1], atol=1e-9)
            R_c = T[c, :3, :3] @ R
            ctr_c = T[c, :3, :3] @ b + T[c, :3, 3]
            np.testing.assert_allclose(np.asarray(view.rotation_cam[c]), R_c, atol=1e-14)
            np.testing.assert_allclose(np.asarray(view.center_cam[c]), ctr_c, atol=1e-14)
            want_n, _ = np_circle_conic(K[c], R_c, ctr_c, np.asarray(0.012))
            np.testing.assert_allclose(np.asarray(view.conic_normalized[c]), want_n, atol=1e-12)
    # A needle between the two camera centres' depth planes: behind camera 1 only.
    T_back = T.copy()
    T_back[1, :3, :3] = np.diag([1.0, -1.0, -1.0])
    T_back[1, :3, 3] = [0.0, 0.0, 0.05]
    view = view_fn(
        jnp.asarray([0.0, 0.0, 0.12]), jnp.eye(3), scene._replace(extrinsics=jnp.asarray(T_back))
    )
    np.testing.assert_array_equal(np.asarray(view.in_front), [True, False])
    assert all(np.all(np.isfinite(np.asarray(x))) for x in view)


# ---------------------------------------------------------------- conic <-> ellipse


def random_ellipses(rng, n, max_center=2000.0):
    center = rng.uniform(-max_center, max_center, size=(n, 2))
    major = rng.uniform(2.0, 600.0, size=n)
    minor = major * rng.uniform(0.05, 0.999, size=n)
    angle = rng.uniform(-PI / 2, PI / 2, size=n)
    return center, np.stack([major, minor], -1), angle


def ellipse_points(center, semi_axes, angle, t):
    ca, sa = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x = semi_axes[:, :1] * np.cos(t)
    y = semi_axes[:, 1:] * np.sin(t)
    return np.stack([center[:, :1] + ca * x - sa * y, center[:, 1:] + sa * x + ca * y], -1)


def test_ellipse_conic_round_trip(x64):
    rng = np.random.default_rng(5)
    center, axes, angle = random_ellipses(rng, 500)
    ell = conic.Ellipse(jnp.asarray(center), jnp.asarray(axes), jnp.asarray(angle))
    C = np.asarray(to_conic_batch(ell))
    # The conic passes through the parametric points (an independent check).
    pts = ellipse_points(center, axes, angle, np.linspace(0, 2 * PI, 16))
    assert np.max(np.abs(np_sampson(C, pts))) < 1e-7
    back, ok = to_ellipse_batch(jnp.asarray(C))
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(np.asarray(back.center_px), center, rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(back.semi_axes_px), axes, rtol=1e-9)
    assert np.max(angle_diff_mod_pi(np.asarray(back.angle_rad), angle)) < 1e-9
    a_back = np.asarray(back.angle_rad)
    assert np.all((a_back >= -PI / 2) & (a_back < PI / 2))
    # conic -> ellipse -> conic for needle conics (any scale and sign of the input).
    K, R, ctr, r, _ = random_needles(rng, 300)
    C_needle = np.asarray(circle_conic_batch(*map(jnp.asarray, (R, ctr, r, K))))
    scaled = C_needle * rng.uniform(-1e3, 1e3, size=(300, 1, 1))
    e, ok = to_ellipse_batch(jnp.asarray(scaled))
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(np.asarray(to_conic_batch(e)), C_needle, atol=1e-9)


def cv2_ellipse(points):
    """cv2.fitEllipse converted: full diameters (w, h) -> semi-axes (major, minor) and
    the angle of w in degrees -> the major-axis angle in radians, in [-pi/2, pi/2)."""
    (cx, cy), (w, h), angle_deg = cv2.fitEllipse(np.asarray(points, np.float32))
    major_angle = np.deg2rad(angle_deg) + (PI / 2 if w <= h else 0.0)
    major, minor = max(w, h) / 2.0, min(w, h) / 2.0
    return np.array([cx, cy]), np.array([major, minor]), (major_angle + PI / 2) % PI - PI / 2


def test_ellipse_parameters_agree_with_opencv_fit_ellipse(x64):
    rng = np.random.default_rng(6)
    n = 200
    K, R, ctr, r, _ = random_needles(rng, n, image_size=(1280, 720))
    px = np_needle_px(K, R, ctr, r, np.tile(np.linspace(0, 2 * PI, 60, endpoint=False), (n, 1)))
    e, ok = to_ellipse_batch(circle_conic_batch(*map(jnp.asarray, (R, ctr, r, K))))
    assert bool(jnp.all(ok))
    got_c, got_ax, got_a = (np.asarray(x) for x in e)
    for k in range(n):
        want_c, want_ax, want_a = cv2_ellipse(px[k])
        # OpenCV fits float32 points: ~1e-4 px of input rounding at 1000 px.
        np.testing.assert_allclose(got_c[k], want_c, atol=2e-3)
        np.testing.assert_allclose(got_ax[k], want_ax, rtol=1e-4, atol=2e-3)
        if want_ax[1] < 0.99 * want_ax[0]:  # the angle is meaningful
            assert angle_diff_mod_pi(got_a[k], want_a) < 1e-3


@pytest.mark.parametrize("image_size", [(256, 256), (1920, 1080)])
def test_ellipse_parameters_agree_with_opencv_fit_ellipse_float32(image_size):
    """The library's float32 path: a normalised pixel conic's entries are about 1/f^2,
    1e-6 at HD focal lengths, so its roundness test must be relative to them (an
    absolute 10 eps once set the angle of most HD ellipses to 0)."""
    rng = np.random.default_rng(16)
    n = 200
    K, R, ctr, r, _ = random_needles(rng, n, image_size=image_size)
    px = np_needle_px(K, R, ctr, r, np.tile(np.linspace(0, 2 * PI, 60, endpoint=False), (n, 1)))
    args = (jnp.asarray(x, jnp.float32) for x in (R, ctr, r, K))
    e, ok = to_ellipse_batch(circle_conic_batch(*args))
    assert bool(jnp.all(ok))
    got_c, got_ax, got_a = (np.asarray(x, np.float64) for x in e)
    meaningful = 0
    for k in range(n):
        want_c, want_ax, want_a = cv2_ellipse(px[k])
        np.testing.assert_allclose(got_c[k], want_c, atol=0.05 + 1e-4 * image_size[0])
        np.testing.assert_allclose(got_ax[k], want_ax, rtol=2e-3, atol=0.05)
        if want_ax[1] < 0.99 * want_ax[0]:  # the angle is meaningful
            meaningful += 1
            assert angle_diff_mod_pi(got_a[k], want_a) < 5e-3, (k, got_a[k], want_a)
    assert meaningful > n // 2


def conic_with_unit_constant(center, axes, angle):
    """The conic scaled so that its constant term (value at the origin) is exactly 1."""
    C = np.asarray(to_conic_batch(conic.Ellipse(*map(jnp.asarray, (center, axes, angle)))))
    return C / C[:, 2:, 2:]


def test_major_minor_branch_when_the_origin_is_inside(x64):
    """Constant term fixed to 1 (the paper's form): an ellipse around the image origin
    has a + c < 0 before normalisation; the axes must not swap."""
    rng = np.random.default_rng(7)
    n = 200
    axes = np.stack([rng.uniform(50, 300, n), rng.uniform(5, 49, n)], -1)
    angle = rng.uniform(-PI / 2, PI / 2, n)
    center = rng.uniform(-0.5, 0.5, size=(n, 2)) * axes[:, 1:]  # origin well inside
    C = conic_with_unit_constant(center, axes, angle)
    assert np.all(C[:, 0, 0] + C[:, 1, 1] < 0)
    for scale in (1.0, -1.0, 1e-6):
        e, ok = to_ellipse_batch(jnp.asarray(scale * C))
        assert bool(jnp.all(ok))
        np.testing.assert_allclose(np.asarray(e.semi_axes_px), axes, rtol=1e-9)
        np.testing.assert_allclose(np.asarray(e.center_px), center, atol=1e-9)
        assert np.max(angle_diff_mod_pi(np.asarray(e.angle_rad), angle)) < 1e-9
    # And outside (a + c > 0 with the constant 1): same answers.
    center_out = center + 1000.0
    C_out = conic_with_unit_constant(center_out, axes, angle)
    assert np.all(C_out[:, 0, 0] + C_out[:, 1, 1] > 0)
    e, ok = to_ellipse_batch(jnp.asarray(C_out))
    np.testing.assert_allclose(np.asarray(e.semi_axes_px), axes, rtol=1e-8)


@jax.jit
def _semi_axes_grad(C):
    return jax.grad(lambda c: jnp.sum(conic.conic_to_ellipse(c)[0].semi_axes_px))(C)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_circles_and_45_degree_ellipses_where_a_equals_c(dtype):
    """a == c: a circle (angle undefined but finite, equal axes) and ellipses at +-45
    degrees, where the paper's atan(2b / (a - c)) / 2 breaks."""
    with jax.enable_x64(dtype == jnp.float64):
        cx, cy, rho = 310.0, 245.0, 40.0
        circle = np.array(
            [[1.0, 0.0, -cx], [0.0, 1.0, -cy], [-cx, -cy, cx * cx + cy * cy - rho * rho]]
        )
        # a = c, b = +-0.3 a: eigenvalues 1.3 a and 0.7 a, the major axis along the 0.7 one.
        scale_px = 40.0
        mats = [circle]
        for b in (0.3, -0.3):
            A = np.array([[1.0, b], [b, 1.0]]) / scale_px**2
            ctr = np.array([cx, cy])
            f = ctr @ A @ ctr - 1.0
            mats.append(np.block([[A, -(A @ ctr)[:, None]], [-(A @ ctr)[None], np.array([[f]])]]))
        C = jnp.asarray(np.stack(mats), dtype)
        e, ok = to_ellipse_batch(C)
        assert bool(jnp.all(ok))
        tol = 1e-3 if dtype == jnp.float32 else 1e-9
        np.testing.assert_allclose(np.asarray(e.center_px), [[cx, cy]] * 3, rtol=tol)
        np.testing.assert_allclose(np.asarray(e.semi_axes_px[0]), [rho, rho], rtol=tol)
        np.testing.assert_allclose(
            np.asarray(e.semi_axes_px[1:]),
            [[scale_px / np.sqrt(0.7), scale_px / np.sqrt(1.3)]] * 2,
            rtol=tol,
        )
        assert angle_diff_mod_pi(float(e.angle_rad[1]), -PI / 4) < tol
        assert angle_diff_mod_pi(float(e.angle_rad[2]), PI / 4) < tol
        assert np.all(np.isfinite(np.asarray(e.angle_rad)))
        # Gradients stay finite at the circle (the eigenvalue gap is zero there).
        grad = _semi_axes_grad(C[0])
        assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_non_ellipses_are_flagged_with_finite_outputs(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        mats = {
            "hyperbola": [[1, 0, 0], [0, -1, 0], [0, 0, -1]],
            "rotated hyperbola": [[0, 1, -3], [1, 0, -2], [-3, -2, 1]],
            "hyperbola in pixels": [[1e-4, 0, -0.03], [0, -2e-4, 0.05], [-0.03, 0.05, 1]],
            "parabola": [[1, 0, 0], [0, 0, -0.5], [0, -0.5, 0]],
            "imaginary ellipse": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            "point ellipse": [[1, 0, -2], [0, 1, -3], [-2, -3, 13]],
            "double line": [[1, 0, 0], [0, 0, 0], [0, 0, -1]],
            "zero": [[0, 0, 0], [0, 0, 0], [0, 0, 0]],
        }
        C = jnp.asarray(np.stack([np.asarray(m, np.float64) for m in mats.values()]), dtype)
        e, ok = to_ellipse_batch(C)
        for name, flag in zip(mats, np.asarray(ok), strict=True):
            assert not flag, name
        for field in e:
            assert np.all(np.isfinite(np.asarray(field)))
        # Sampson distances to them are finite too.
        d = jax.vmap(conic.sampson_distance, (0, None))(C, jnp.asarray([1.0, 2.0], dtype))
        assert np.all(np.isfinite(np.asarray(d)))


# ---------------------------------------------------------------- Sampson distance


def test_sampson_distance_closed_form_for_a_circle(x64):
    """For (x - cx)^2 + (y - cy)^2 = rho^2 and a point at radius rho + d, the Sampson
    distance is ((rho + d)^2 - rho^2) / (2 (rho + d)): signed, negative inside."""
    rng = np.random.default_rng(8)
    cx, cy, rho = 400.0, -150.0, 35.0
    C = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [-cx, -cy, cx * cx + cy * cy - rho * rho]])
    d = rng.uniform(-20.0, 20.0, size=200)
    t = rng.uniform(0, 2 * PI, size=200)
    px = np.stack([cx + (rho + d) * np.cos(t), cy + (rho + d) * np.sin(t)], -1)
    want = ((rho + d) ** 2 - rho**2) / (2 * (rho + d))
    samp = jax.jit(jax.vmap(conic.sampson_distance, (None, 0)))
    for scale in (1.0, 1e-5, 7e3):
        got = np.asarray(samp(jnp.asarray(scale * C), jnp.asarray(px)))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # A negative scale flips the sign (the observation models use the normalised conic).
    got = np.asarray(samp(jnp.asarray(-C), jnp.asarray(px)))
    np.testing.assert_allclose(got, -want, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(
        np.asarray(samp(conic.normalize_conic(jnp.asarray(-C)), jnp.asarray(px))), want, rtol=1e-10
    )


def test_sampson_normalized_equals_pixel_form(x64):
    rng = np.random.default_rng(9)
    K, R, ctr, r, _ = random_needles(rng, 200)
    K[:, 0, 1] = rng.uniform(-3.0, 3.0, size=200)  # skew
    px = np_needle_px(K, R, ctr, r, rng.uniform(0, 2 * PI, size=(200, 10)))
    px = px + rng.normal(scale=3.0, size=px.shape)
    d_px, d_n = sampson_on_samples_batch(*map(jnp.asarray, (R, ctr, r, K, px)))
    _, c_px = np_circle_conic(K, R, ctr, r)
    np.testing.assert_allclose(np.asarray(d_px), np_sampson(c_px, px), rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(np.asarray(d_n), np.asarray(d_px), rtol=1e-8, atol=1e-9)


# ---------------------------------------------------------------- arc-aware distance


ARC_CASES = (120, 12)  # needles, points per needle (one compile for both tests)


def point_to_polyline(points, polyline):
    """Exact distances (float64) from (K, 2) points to a (S, 2) polyline."""
    a, ab = polyline[:-1], np.diff(polyline, axis=0)
    t = np.einsum("ksi,si->ks", points[:, None] - a[None], ab) / np.sum(ab * ab, axis=1)
    foot = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - foot, axis=-1), axis=1)


def brute_force_arc_distance(K, R, ctr, r, arc, px, samples=20_000):
    out = np.zeros(px.shape[:2])
    for k in range(px.shape[0]):
        angles = np.linspace(0.0, arc[k], samples)[None]
        poly = np_needle_px(K[k : k + 1], R[k : k + 1], ctr[k : k + 1], r[k : k + 1], angles)[0]
        out[k] = point_to_polyline(px[k], poly)
    return out


def test_arc_distance_matches_brute_force():
    rng = np.random.default_rng(10)
    n, per = ARC_CASES
    K, R, ctr, r, _ = random_needles(rng, n)
    arc = rng.uniform(0.5 * PI, 1.2 * PI, size=n)
    # Points near the needle, including just beyond the tail and the tip.
    phi = rng.uniform(-0.2, arc[:, None] + 0.2, size=(n, per))
    off = rng.normal(size=(n, per, 2))
    off *= rng.uniform(0.0, 8.0, size=(n, per, 1)) / np.linalg.norm(off, axis=-1, keepdims=True)
    px = np_needle_px(K, R, ctr, r, phi) + off
    want = brute_force_arc_distance(K, R, ctr, r, arc, px)
    with jax.enable_x64(True):
        got = np.asarray(arc_distance_batch(*map(jnp.asarray, (R, ctr, r, arc, K, px))))
    np.testing.assert_allclose(got, want, rtol=0, atol=0.01)
    with jax.enable_x64(False):  # other test modules may have switched x64 on globally
        got32 = arc_distance_batch(*(jnp.asarray(a, jnp.float32) for a in (R, ctr, r, arc, K, px)))
    assert got32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got32), want, rtol=0, atol=0.01)


def test_arc_distance_for_needles_seen_nearly_edge_on(x64):
    """Needle planes within 3 deg of the line of sight (paper scene): the image arc folds
    back on itself and a pixel beside the fold has minima in two basins.  The second
    start is then the best coarse local minimum away from the first, not the first's
    neighbour (which once left a pixel 0.06 px from the arc scored 1.1 px, for these
    seeds).  Never below the brute force (to its resolution); within 0.25 px (0.18 px
    at worst here, 0.2 % of the pixels above 0.01 px)."""
    rng = np.random.default_rng(11)
    K = np.array([[221.7, 0, 127.5], [0, 221.7, 127.5], [0, 0, 1]])
    r, arc = 5.4e-3, PI
    phis = np.linspace(0, arc, 40001)
    quat_to_matrix = jax.jit(so3.matrix_from_quat)
    cases, wants = [], []
    while len(cases) < 100:
        q = rng.normal(size=4)
        R = np.asarray(quat_to_matrix(jnp.asarray(q / np.linalg.norm(q))))
        t = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.04, 0.07)])
        if abs(R[:, 2] @ t / np.linalg.norm(t)) > 0.05:
            continue
        P = (r * np.cos(phis))[:, None] * R[:, 0] + (r * np.sin(phis))[:, None] * R[:, 1] + t
        uv = P @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        pts = uv[rng.integers(0, len(uv), 30)] + rng.normal(size=(30, 2)) * 2.0
        cases.append((R, t, pts))
        wants.append(np.sqrt(((uv[None] - pts[:, None]) ** 2).sum(-1)).min(1))
    R, t, pts = (np.stack(c) for c in zip(*cases, strict=True))
    n = len(cases)
    Ks = np.broadcast_to(K, (n, 3, 3))
    got = arc_distance_batch(*map(jnp.asarray, (R, t, np.full(n, r), np.full(n, arc), Ks, pts)))
    errors = (np.asarray(got) - np.stack(wants)).ravel()
    assert errors.min() > -1e-3  # the brute force's own resolution (40001 samples)
    assert errors.max() < 0.25, errors.max()
    assert np.mean(errors > 0.01) < 0.01


def test_arc_distance_is_large_on_the_unseen_part_of_the_ellipse(x64):
    rng = np.random.default_rng(11)
    n, per = ARC_CASES
    K, R, ctr, r, _ = random_needles(rng, n)
    arc = np.full(n, 3 * PI / 4)
    unseen = rng.uniform(arc[0] + 0.5, 2 * PI - 0.5, size=(n, per))
    px = np_needle_px(K, R, ctr, r, unseen)
    d_px, d_n = sampson_on_samples_batch(*map(jnp.asarray, (R, ctr, r, K, px)))
    assert np.max(np.abs(np.asarray(d_px))) < 1e-6
    assert np.max(np.abs(np.asarray(d_n))) < 1e-6
    got = np.asarray(arc_distance_batch(*map(jnp.asarray, (R, ctr, r, arc, K, px))))
    want = brute_force_arc_distance(K, R, ctr, r, arc, px)
    np.testing.assert_allclose(got, want, atol=0.01)
    # Far from the needle: at least a fifth of the projected needle radius away.
    size_px = K[:, 0, 0] * r / ctr[:, 2]
    assert np.all(got > 0.2 * size_px[:, None] * np.abs(R[:, 2, 2])[:, None])
    assert np.all(got > 0.5)


# ---------------------------------------------------------------- gradients w.r.t. the pose

GRAD_K = np.array([[700.0, 0.0, 639.5], [0.0, 702.0, 359.5], [0.0, 0.0, 1.0]])
GRAD_T = np.eye(4)
GRAD_T[:3, :3] = cv2.Rodrigues(np.array([0.2, -0.1, 0.05]))[0]
GRAD_T[:3, 3] = [0.003, -0.002, 0.15]
GRAD_RADIUS = 0.012
GRAD_ARC = 3 * PI / 4


def pose_features(pose, K, T, radius, pixels):
    """Normalised pixel conic and Sampson distances (pixel and normalised forms) of fixed
    pixels, as functions of the needle pose [b, q] (JAX)."""
    R_c = T[:3, :3] @ so3.exp(pose[3:])
    ctr_c = T[:3, :3] @ pose[:3] + T[:3, 3]
    C_n = conic.circle_conic_normalized(R_c, ctr_c, radius)
    C_px = conic.pixel_conic(C_n, K)
    d_px = jax.vmap(conic.sampson_distance, (None, 0))(C_px, pixels)
    m = camera.normalized_from_pixel(pixels, K)
    d_n = jax.vmap(conic.sampson_distance_normalized, (None, 0, None))(C_n, m, K)
    return C_px, d_px, d_n


def pose_arc_distance(pose, K, T, radius, pixels):
    """Arc distances of fixed pixels as a function of the pose (JAX)."""
    R_c = T[:3, :3] @ so3.exp(pose[3:])
    ctr_c = T[:3, :3] @ pose[:3] + T[:3, 3]
    return conic.arc_distance_px(R_c, ctr_c, radius, jnp.asarray(GRAD_ARC, pose.dtype), K, pixels)


def pose_features_np(pose, K, T, radius, pixels):
    """The conic and Sampson distances in float64 NumPy (inverse form, OpenCV)."""
    R_c = T[:3, :3] @ cv2.Rodrigues(np.asarray(pose[3:], np.float64))[0]
    ctr_c = T[:3, :3] @ pose[:3] + T[:3, 3]
    _, C_px = np_circle_conic(K, R_c, ctr_c, np.asarray(radius))
    return C_px, np_sampson(C_px, pixels)


def five_point_diff(fn, x, h=1e-5):
    """Fourth-order central differences of fn (returning a tuple of arrays) at x."""
    cols = []
    for e in np.eye(x.size):
        f = [fn(x + k * h * e) for k in (2, 1, -1, -2)]
        cols.append(
            [(8 * (p1 - m1) - (p2 - m2)) / (12 * h) for p2, p1, m1, m2 in zip(*f, strict=True)]
        )
    return [np.stack(c, axis=-1) for c in zip(*cols, strict=True)]


def gradient_test_poses(rng):
    """Rotation angles 0 and pi (axes chosen so that the camera does not see the needle
    edge-on) and random poses, each with a random position."""
    rotvecs = [np.zeros(3), PI * np.array([1.0, 0.0, 0.0]), PI * np.array([0.6, 0.8, 0.0])]
    while len(rotvecs) < 7:
        axis = rng.normal(size=3)
        w = axis / np.linalg.norm(axis) * rng.uniform(0.2, 2.8)
        if abs((GRAD_T[:3, :3] @ cv2.Rodrigues(w)[0])[2, 2]) > 0.3:
            rotvecs.append(w)
    return [np.concatenate([rng.uniform(-0.005, 0.005, size=3), w]) for w in rotvecs]


def test_gradients_wrt_pose_match_finite_differences(x64):
    rng = np.random.default_rng(12)
    jac_rev = jax.jit(jax.jacrev(pose_features))
    jac_fwd = jax.jit(jax.jacfwd(pose_features))
    arc_jac = jax.jit(jax.jacrev(pose_arc_distance))
    arc_fn = jax.jit(pose_arc_distance)
    for pose in gradient_test_poses(rng):
        # Pixels near the projected arc, off it by up to 3 px.
        R_c = GRAD_T[:3, :3] @ cv2.Rodrigues(pose[3:])[0]
        ctr_c = GRAD_T[:3, :3] @ pose[:3] + GRAD_T[:3, 3]
        angles = np.linspace(0.3, GRAD_ARC - 0.3, 5)[None]
        radius = np.array([GRAD_RADIUS])
        pixels = np_needle_px(GRAD_K[None], R_c[None], ctr_c[None], radius, angles)[0]
        pixels = pixels + rng.uniform(-3.0, 3.0, size=pixels.shape)
        args = tuple(map(jnp.asarray, (GRAD_K, GRAD_T, GRAD_RADIUS, pixels)))
        fd_conic, fd_d = five_point_diff(
            lambda p, px=pixels: pose_features_np(p, GRAD_K, GRAD_T, GRAD_RADIUS, px), pose
        )
        for jac in (jac_rev, jac_fwd):
            g_conic, g_dpx, g_dn = (np.asarray(x) for x in jac(jnp.asarray(pose), *args))
            for g in (g_conic, g_dpx, g_dn):
                assert np.all(np.isfinite(g))
            np.testing.assert_allclose(g_conic, fd_conic, atol=1e-6 * np.max(np.abs(fd_conic)))
            np.testing.assert_allclose(g_dpx, fd_d, atol=1e-6 * np.max(np.abs(fd_d)))
            np.testing.assert_allclose(g_dn, fd_d, atol=1e-6 * np.max(np.abs(fd_d)))
        # The arc distance (minimiser inside the arc here, so smooth) against differences
        # of itself: the gradient through the refinement steps is the envelope gradient.
        (fd_arc,) = five_point_diff(
            lambda p, a=args: (np.asarray(arc_fn(jnp.asarray(p), *a)),), pose
        )
        g_arc = np.asarray(arc_jac(jnp.asarray(pose), *args))
        assert np.all(np.isfinite(g_arc))
        np.testing.assert_allclose(g_arc, fd_arc, atol=1e-5 * np.max(np.abs(fd_arc)))


def test_arc_distance_derivatives_at_the_tip_end_and_along_the_arc(x64):
    """The custom JVP of ``arc_distance_px`` (derivative at the found angle, held fixed)
    against central differences of the distance itself, forward and reverse mode: for
    pixels whose closest arc point is inside the arc, and for pixels past the tip,
    whose closest point is the tip end, which moves with ``arc_rad``."""
    rng = np.random.default_rng(5)
    pose = gradient_test_poses(rng)[3]
    R_c = GRAD_T[:3, :3] @ cv2.Rodrigues(pose[3:])[0]
    ctr_c = GRAD_T[:3, :3] @ pose[:3] + GRAD_T[:3, 3]
    radius = np.array([GRAD_RADIUS])
    inside = np_needle_px(GRAD_K[None], R_c[None], ctr_c[None], radius, [[0.5, 1.2, 2.0]])[0]
    past_tip = np_needle_px(
        GRAD_K[None], R_c[None], ctr_c[None], radius, [[GRAD_ARC + 0.25, GRAD_ARC + 0.4]]
    )[0]
    pixels = np.concatenate([inside + rng.uniform(-2.0, 2.0, inside.shape), past_tip])

    def dist(x):  # x = (pose (6), arc, radius, pixels (10))
        R = jnp.asarray(GRAD_T[:3, :3]) @ so3.exp(x[3:6])
        ctr = jnp.asarray(GRAD_T[:3, :3]) @ x[:3] + jnp.asarray(GRAD_T[:3, 3])
        return conic.arc_distance_px(R, ctr, x[7], x[6], jnp.asarray(GRAD_K), x[8:].reshape(-1, 2))

    x = np.concatenate([pose, [GRAD_ARC, GRAD_RADIUS], pixels.ravel()])
    fn = jax.jit(dist)
    (fd,) = five_point_diff(lambda p: (np.asarray(fn(jnp.asarray(p))),), x, h=1e-7)
    j_rev = np.asarray(jax.jit(jax.jacrev(dist))(jnp.asarray(x)))
    j_fwd = np.asarray(jax.jit(jax.jacfwd(dist))(jnp.asarray(x)))
    np.testing.assert_allclose(j_fwd, j_rev, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(j_rev, fd, atol=1e-5 * np.max(np.abs(fd)))
    # Past the tip the distance grows as the arc shrinks; inside it does not depend on
    # the arc's length.
    assert np.all(j_rev[3:, 6] < -1.0)
    np.testing.assert_allclose(j_rev[:3, 6], 0.0, atol=1e-9)
    # With respect to its own pixel, a distance's gradient is a unit vector.
    for k in range(5):
        np.testing.assert_allclose(np.linalg.norm(j_rev[k, 8 + 2 * k : 10 + 2 * k]), 1.0, rtol=1e-6)
