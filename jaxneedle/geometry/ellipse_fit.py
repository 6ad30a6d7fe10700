"""Ellipse fitting to a fixed-size, masked set of pixels (jit-, vmap- and grad-safe).

Two fits, both written for ONE point set (vmap over a batch at the call site):

* :func:`fit_ellipse_direct` -- the paper's least squares with the constant term
  fixed to 1 (``a x^2 + 2b xy + c y^2 + 2d x + 2e y + 1 = 0``): exact through 5
  points, least squares for more.  Used by the EP and Pose baselines.  May return a
  hyperbola, which is reported with ``status == STATUS_NOT_ELLIPSE``.
* :func:`fit_ellipse_fitzgibbon` -- the ellipse-specific fit of Fitzgibbon et al.
  (1999) in the numerically stable form of Halir & Flusser (1998), the method behind
  ``cv2.fitEllipseDirect``.  Never returns a hyperbola, but shrinks short arcs.

Inputs are ``(K, 2)`` pixels with a ``(K,)`` validity mask; invalid points get zero
weight, so shapes never depend on the data.  Both fits work in Hartley-normalised
coordinates (valid points centred on their centroid and scaled to a mean distance of
sqrt(2)), which keeps float32 accurate for pixels in the thousands, and return the
conic in PIXELS (unit Frobenius norm, ``C[0,0] + C[1,1] >= 0``) plus the ellipse
parameters (computed in the normalised frame, then mapped back, so they do not suffer
from the cancellation in the pixel conic's constant term).

Failures never raise inside jit and never produce NaN: ``status`` says what happened
and the numeric fields then hold a harmless default (the circle centred on the
centroid of the valid points with their mean distance as radius).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry.conic import Ellipse, conic_to_ellipse, normalize_conic

#: The fit succeeded and is a real ellipse.
STATUS_OK = 0
#: Fewer than 5 valid points.
STATUS_TOO_FEW_POINTS = 1
#: The fitted conic is not a real ellipse (hyperbola, parabola, imaginary ellipse).
STATUS_NOT_ELLIPSE = 2
#: Degenerate or ill-conditioned point set (collinear, repeated points, ...).
STATUS_DEGENERATE = 3

#: Minimum number of valid points for a fit.
MIN_POINTS = 5


class EllipseFit(NamedTuple):
    """Result of an ellipse fit (one point set)."""

    conic: Array  # (3, 3) pixel conic, unit Frobenius norm, C[0,0] + C[1,1] >= 0
    ellipse: Ellipse  # centre (2,) px, semi-axes (2,) px (major, minor), angle () rad
    status: Array  # () int32, STATUS_*


def _eps(x: Array) -> float:
    return float(jnp.finfo(x.dtype).eps)


def _safe_sqrt(x: Array) -> Array:
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _check_inputs(px: Array, valid: Array) -> tuple[Array, Array]:
    """Shape checks (static, so they run at trace time) and padding to >= 5 rows."""
    px = jnp.asarray(px)
    valid = jnp.asarray(valid)
    if px.ndim != 2 or px.shape[-1] != 2:
        raise ValueError(f"px: expected shape (K, 2), got {px.shape}")
    if valid.shape != px.shape[:1]:
        raise ValueError(f"valid: expected shape ({px.shape[0]},), got {valid.shape}")
    if not jnp.issubdtype(px.dtype, jnp.floating):
        px = px.astype(jnp.result_type(float))
    valid = valid.astype(bool)
    px = jnp.where(valid[:, None], px, 0.0)  # invalid rows may hold NaN / garbage
    if px.shape[0] < MIN_POINTS:  # static: pad so that the solvers see a square system
        pad = MIN_POINTS - px.shape[0]
        px = jnp.concatenate([px, jnp.zeros((pad, 2), px.dtype)])
        valid = jnp.concatenate([valid, jnp.zeros((pad,), bool)])
    return px, valid


def _hartley(px: Array, weight: Array) -> tuple[Array, Array, Array]:
    """Centroid, isotropic scale and normalised points of the weighted point set."""
    count = jnp.sum(weight)
    count_safe = jnp.maximum(count, 1.0)
    mean = jnp.sum(weight[:, None] * px, axis=0) / count_safe
    centred = px - mean
    dist = _safe_sqrt(jnp.sum(centred * centred, axis=-1))
    mean_dist = jnp.sum(weight * dist) / count_safe
    ok = mean_dist > 1e3 * _eps(px) * (1.0 + jnp.max(jnp.abs(mean)))
    scale = jnp.where(ok, jnp.sqrt(2.0) / jnp.where(ok, mean_dist, 1.0), 1.0)
    return mean, scale, centred * scale


def _to_pixel(conic_n: Array, mean: Array, scale: Array) -> Array:
    """Pixel conic ``H^T C_n H`` for ``u_n = H u``, ``H = [[s, 0, -s mx], [0, s, -s my]]``."""
    zero = jnp.zeros_like(scale)
    one = jnp.ones_like(scale)
    h = jnp.stack(
        [
            jnp.stack([scale, zero, -scale * mean[0]]),
            jnp.stack([zero, scale, -scale * mean[1]]),
            jnp.stack([zero, zero, one]),
        ]
    )
    return normalize_conic(h.T @ conic_n @ h)


def _finish(
    conic_n: Array,
    mean: Array,
    scale: Array,
    px: Array,
    weight: Array,
    degenerate: Array,
) -> EllipseFit:
    """Status, pixel conic and ellipse parameters from a conic in normalised coordinates."""
    dtype = px.dtype
    conic_n = normalize_conic(conic_n)
    ell_n, is_ellipse = conic_to_ellipse(conic_n)
    center = mean + ell_n.center_px / scale
    axes = ell_n.semi_axes_px / scale
    conic_px = _to_pixel(conic_n, mean, scale)
    finite = (
        jnp.all(jnp.isfinite(conic_px))
        & jnp.all(jnp.isfinite(center))
        & jnp.all(jnp.isfinite(axes))
        & jnp.isfinite(ell_n.angle_rad)
    )
    count = jnp.sum(weight)
    status = jnp.where(
        count < MIN_POINTS,
        STATUS_TOO_FEW_POINTS,
        jnp.where(
            degenerate | ~finite,
            STATUS_DEGENERATE,
            jnp.where(is_ellipse, STATUS_OK, STATUS_NOT_ELLIPSE),
        ),
    ).astype(jnp.int32)
    ok = status == STATUS_OK

    # Harmless default: circle on the centroid with the mean distance as radius (1 px min).
    dist = _safe_sqrt(jnp.sum((px - mean) ** 2, axis=-1))
    radius = jnp.sum(weight * dist) / jnp.maximum(count, 1.0)
    radius = jnp.where(radius > 1.0, radius, 1.0)
    default_ellipse = Ellipse(
        center_px=mean,
        semi_axes_px=jnp.stack([radius, radius]),
        angle_rad=jnp.zeros((), dtype),
    )
    one = jnp.ones((), dtype)
    zero = jnp.zeros((), dtype)
    default_conic = normalize_conic(
        jnp.stack(
            [
                jnp.stack([one, zero, -mean[0]]),
                jnp.stack([zero, one, -mean[1]]),
                jnp.stack([-mean[0], -mean[1], mean @ mean - radius * radius]),
            ]
        )
    )
    ellipse = Ellipse(
        center_px=jnp.where(ok, jnp.where(finite, center, 0.0), default_ellipse.center_px),
        semi_axes_px=jnp.where(ok, jnp.where(finite, axes, 1.0), default_ellipse.semi_axes_px),
        angle_rad=jnp.where(ok, jnp.where(finite, ell_n.angle_rad, 0.0), default_ellipse.angle_rad),
    )
    conic = jnp.where(ok, jnp.where(finite, conic_px, 0.0), default_conic)
    return EllipseFit(conic=conic, ellipse=ellipse, status=status)


def fit_ellipse_direct(px: Array, valid: Array, constant_at: str = "centroid") -> EllipseFit:
    """The paper's direct least-squares conic fit with the constant term fixed to 1.

    Solves ``a x^2 + 2b xy + c y^2 + 2d x + 2e y + 1 = 0`` for the valid points: the
    interpolating conic for exactly 5 points, least squares for more.  The system is
    formed and solved (Householder QR, never the normal equations) in Hartley-normalised
    coordinates.

    Which "constant term" is fixed matters only for more than 5 points (for exactly 5
    the interpolating conic is unique, whatever its scale):

    * ``constant_at="centroid"`` (default): the constant term is fixed to 1 in the
      normalised frame, i.e. the conic's value at the centroid of the points.  The
      result is then invariant to translations, rotations and scalings of the image,
      and the constraint can never be degenerate (for an ellipse through the points the
      centroid lies strictly inside it, where the conic is non-zero).
    * ``constant_at="pixel_origin"``: exactly the paper's pixel-frame least squares (the
      conic's value at pixel (0, 0) fixed to 1), solved as a constrained least squares
      in the normalised frame.  Depends on where the image origin is; degenerate when
      the conic passes through pixel (0, 0).

    Args:
      px: (K, 2) pixels (x right, y down).
      valid: (K,) bool mask; invalid rows are ignored.
      constant_at: "centroid" or "pixel_origin" (static).

    Returns:
      EllipseFit; ``status`` is STATUS_TOO_FEW_POINTS for < 5 valid points,
      STATUS_DEGENERATE for a rank-deficient system, STATUS_NOT_ELLIPSE when the conic
      is a hyperbola / parabola / imaginary (``b^2 - a c >= 0`` ...).

    Raises:
      ValueError: on bad shapes or an unknown ``constant_at``.

    Example:
      >>> t = jnp.linspace(0.0, 2.0, 5)
      >>> pts = jnp.stack([100 + 30 * jnp.cos(t), 80 + 10 * jnp.sin(t)], axis=-1)
      >>> fit = fit_ellipse_direct(pts, jnp.ones(5, bool))
      >>> int(fit.status), [round(float(v), 3) for v in fit.ellipse.semi_axes_px]
      (0, [30.0, 10.0])
    """
    if constant_at not in ("centroid", "pixel_origin"):
        raise ValueError(f"constant_at: expected 'centroid' or 'pixel_origin', got {constant_at!r}")
    px, valid = _check_inputs(px, valid)
    dtype = px.dtype
    weight = valid.astype(dtype)
    mean, scale, xy = _hartley(px, weight)
    x, y = xy[:, 0], xy[:, 1]
    design = jnp.stack([x * x, 2 * x * y, y * y, 2 * x, 2 * y, jnp.ones_like(x)], axis=-1)

    if constant_at == "centroid":
        g = jnp.zeros((6,), dtype).at[5].set(1.0)
    else:
        o = -scale * mean  # pixel (0, 0) in normalised coordinates
        g = jnp.stack([o[0] * o[0], 2 * o[0] * o[1], o[1] * o[1], 2 * o[0], 2 * o[1], 1.0])
    # theta = g / |g|^2 + N z with N an orthonormal basis of g's complement (Householder).
    g2 = g @ g
    u = g / jnp.sqrt(g2)
    sign = jnp.where(u[5] >= 0.0, 1.0, -1.0)
    v = u + sign * jnp.zeros((6,), dtype).at[5].set(1.0)
    house = jnp.eye(6, dtype=dtype) - 2.0 * jnp.outer(v, v) / (v @ v)
    basis = house[:, :5]
    theta0 = g / g2

    sqrt_w = jnp.sqrt(weight)
    a_mat = sqrt_w[:, None] * (design @ basis)  # (K, 5)
    rhs = -sqrt_w * (design @ theta0)  # (K,)
    # Rank check first (no gradient), then the differentiated QR on a safe matrix: the
    # QR derivative divides by diag(R), so a rank-deficient A must never reach it.
    r_check = jnp.linalg.qr(jax.lax.stop_gradient(a_mat), mode="r")
    r_diag = jnp.abs(jnp.diagonal(r_check))
    well_posed = jnp.min(r_diag) > 1e3 * _eps(px) * jnp.maximum(jnp.max(r_diag), _eps(px))
    a_safe = jnp.where(well_posed, a_mat, jnp.eye(a_mat.shape[0], 5, dtype=dtype))
    q_mat, r_mat = jnp.linalg.qr(a_safe, mode="reduced")
    qtb = jnp.where(well_posed, q_mat.T @ rhs, 0.0)
    z = jax.scipy.linalg.solve_triangular(r_mat, qtb, lower=False)
    theta = theta0 + basis @ z
    a, b, c, d, e, f = theta
    conic_n = jnp.stack([jnp.stack([a, b, d]), jnp.stack([b, c, e]), jnp.stack([d, e, f])])
    return _finish(conic_n, mean, scale, px, weight, ~well_posed)


def adjugate_and_det(m: Array) -> tuple[Array, Array]:
    """Adjugate and determinant of a 3x3 matrix in closed form (no LU, cheap to compile)."""
    cof = jnp.stack(
        [
            jnp.cross(m[1], m[2]),
            jnp.cross(m[2], m[0]),
            jnp.cross(m[0], m[1]),
        ]
    )  # rows are the cofactor rows of m
    return cof.T, m[0] @ cof[0]


def _largest_real_root(t1: Array, t2: Array, t3: Array) -> Array:
    """Largest root of ``l^3 - t1 l^2 + t2 l - t3`` (three real roots assumed).

    Trigonometric (Viete) solution, then two guarded Newton steps to polish it.
    """
    eps = _eps(t1)
    p = t2 - t1 * t1 / 3.0
    q = -2.0 * t1**3 / 27.0 + t1 * t2 / 3.0 - t3
    p_neg = jnp.where(p < -eps, p, -eps)
    m = 2.0 * jnp.sqrt(-p_neg / 3.0)
    arg = (3.0 * q / (2.0 * p_neg)) * jnp.sqrt(-3.0 / p_neg)
    arg = jnp.clip(arg, -1.0 + 10 * eps, 1.0 - 10 * eps)
    root = m * jnp.cos(jnp.arccos(arg) / 3.0) + t1 / 3.0
    for _ in range(2):
        f = ((root - t1) * root + t2) * root - t3
        fp = (3.0 * root - 2.0 * t1) * root + t2
        ok = fp > eps * (1.0 + jnp.abs(t2) + t1 * t1)
        root = jnp.where(ok, root - f / jnp.where(ok, fp, 1.0), root)
    return root


def fit_ellipse_fitzgibbon(px: Array, valid: Array) -> EllipseFit:
    """Ellipse-specific least squares (Fitzgibbon et al. 1999; Halir & Flusser 1998).

    Minimises the algebraic distance ``sum (A x^2 + B xy + C y^2 + D x + E y + F)^2``
    subject to ``4 A C - B^2 = 1`` in Hartley-normalised coordinates (like
    ``cv2.fitEllipseDirect``).  The linear part is eliminated (Halir-Flusser), leaving
    the 3x3 generalised eigenproblem ``M a = l C1 a``; its characteristic cubic is
    solved in closed form and the ellipse solution is the largest root (the only
    non-negative one), its eigenvector the null vector of ``M - l C1`` (largest cross
    product of two rows).  No non-symmetric ``eig``: runs on CPU and GPU, under jit,
    vmap and grad.

    Args:
      px: (K, 2) pixels.
      valid: (K,) bool mask.

    Returns:
      EllipseFit (status STATUS_TOO_FEW_POINTS for < 5 valid points, STATUS_DEGENERATE
      for collinear / degenerate sets).

    Raises:
      ValueError: on bad shapes.
    """
    px, valid = _check_inputs(px, valid)
    dtype = px.dtype
    eps = _eps(px)
    weight = valid.astype(dtype)
    count_safe = jnp.maximum(jnp.sum(weight), 1.0)
    mean, scale, xy = _hartley(px, weight)
    x, y = xy[:, 0], xy[:, 1]
    d1 = jnp.stack([x * x, x * y, y * y], axis=-1)
    d2 = jnp.stack([x, y, jnp.ones_like(x)], axis=-1)
    wd1 = weight[:, None] * d1
    s1 = wd1.T @ d1 / count_safe
    s2 = wd1.T @ d2 / count_safe
    s3 = (weight[:, None] * d2).T @ d2 / count_safe
    # S3 is the (normalised) scatter of (x, y, 1): singular iff the points are collinear.
    adj_s3, det_s3 = adjugate_and_det(s3)
    ok_s3 = det_s3 > 1e3 * eps
    t_mat = -(adj_s3 @ s2.T) / jnp.where(ok_s3, det_s3, 1.0)  # (3, 3): linear part = T a
    m_mat = s1 + s2 @ t_mat
    m_mat = 0.5 * (m_mat + m_mat.T)
    tr_m = jnp.trace(m_mat)
    ok_m = tr_m > eps
    m_mat = m_mat / jnp.where(ok_m, tr_m, 1.0)
    c1 = jnp.array([[0.0, 0.0, 2.0], [0.0, -1.0, 0.0], [2.0, 0.0, 0.0]], dtype)
    # N = C1^-1 M (rows M[2]/2, -M[1], M[0]/2); its eigenvalues are the pencil's.
    n_mat = jnp.stack([0.5 * m_mat[2], -m_mat[1], 0.5 * m_mat[0]])
    t1 = jnp.trace(n_mat)
    t2 = 0.5 * (t1 * t1 - jnp.trace(n_mat @ n_mat))
    t3 = adjugate_and_det(n_mat)[1]
    lam = _largest_real_root(t1, t2, t3)
    pencil = m_mat - lam * c1
    crosses = jnp.stack(
        [
            jnp.cross(pencil[0], pencil[1]),
            jnp.cross(pencil[0], pencil[2]),
            jnp.cross(pencil[1], pencil[2]),
        ]
    )
    norms2 = jnp.sum(crosses * crosses, axis=-1)
    best = jnp.argmax(norms2)
    a1 = crosses[best]
    n2 = norms2[best]
    ok_vec = n2 > eps * eps
    a1 = jnp.where(
        ok_vec, a1 / jnp.sqrt(jnp.where(ok_vec, n2, 1.0)), jnp.array([1.0, 0.0, 1.0], dtype)
    )
    a2 = t_mat @ a1
    big_a, big_b, big_c = a1
    big_d, big_e, big_f = a2
    conic_n = jnp.stack(
        [
            jnp.stack([big_a, 0.5 * big_b, 0.5 * big_d]),
            jnp.stack([0.5 * big_b, big_c, 0.5 * big_e]),
            jnp.stack([0.5 * big_d, 0.5 * big_e, big_f]),
        ]
    )
    degenerate = ~(ok_s3 & ok_m & ok_vec)
    return _finish(conic_n, mean, scale, px, weight, degenerate)
