"""Image conics of the needle circle, ellipse parameters, Sampson and arc distances.

A conic is a symmetric (3, 3) matrix ``C`` with ``u^T C u = 0`` for homogeneous
points ``u = (x, y, 1)``.  Written for one conic / one point; vmap at the call site.
Formulas and pitfalls: ``shared/notes/geometry.md`` (adjugate form, robust scale).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array, lax

from jaxneedle.geometry import camera, fastmath


class Ellipse(NamedTuple):
    """An ellipse in pixels."""

    center_px: Array  # (2,)
    semi_axes_px: Array  # (2,) (major, minor)
    angle_rad: Array  # () direction of the major axis from +x towards +y, [-pi/2, pi/2)


def _eps(x: Array) -> float:
    return float(jnp.finfo(x.dtype).eps)


def _safe_sqrt(x: Array) -> Array:
    """sqrt with a finite gradient at 0 (double where)."""
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def normalize_conic(conic: Array) -> Array:
    """Scale a conic to unit Frobenius norm with ``C[0,0] + C[1,1] >= 0``.

    Never divides by the constant term (which vanishes when the ellipse passes
    through the image origin).
    """
    trace2 = conic[0, 0] + conic[1, 1]
    sign = jnp.where(trace2 >= 0.0, 1.0, -1.0)
    norm = jnp.sqrt(jnp.maximum(jnp.sum(conic * conic), _eps(conic) ** 2))
    return conic * (sign / norm)


def circle_conic_normalized(
    rotation_cam_needle: Array, center_cam_m: Array, radius_m: Array
) -> Array:
    """Conic of the needle circle in normalised image coordinates (``K^-1 u``).

    Uses the adjugate of ``M = [r1 r2 t]`` (rows ``r2 x t``, ``t x r1``, ``r3``), so no
    inverse is formed and the result is safe to differentiate.
    """
    r = rotation_cam_needle
    return conic_from_entries(
        circle_conic_entries(
            [r[0, 0], r[1, 0], r[2, 0]],
            [r[0, 1], r[1, 1], r[2, 1]],
            [r[0, 2], r[1, 2], r[2, 2]],
            [center_cam_m[0], center_cam_m[1], center_cam_m[2]],
            radius_m,
        )
    )


def circle_conic_entries(r1: list, r2: list, r3: list, t: list, radius_m: Array) -> dict:
    """The 6 distinct entries ``{(i, j): C_ij, i <= j}`` of ``circle_conic_normalized``
    (unit Frobenius norm, ``C_00 + C_11 >= 0``) from the columns ``r1, r2, r3`` of
    ``R_cam_needle`` and the centre ``t``, each given as three scalars.

    Scalar by scalar so that, vmapped over particles, everything stays elementwise on
    (N,) arrays (XLA fuses it; batched (3, 3) products and slices are slow on the CPU).
    """
    row1 = [r2[1] * t[2] - r2[2] * t[1], r2[2] * t[0] - r2[0] * t[2], r2[0] * t[1] - r2[1] * t[0]]
    row2 = [t[1] * r1[2] - t[2] * r1[1], t[2] * r1[0] - t[0] * r1[2], t[0] * r1[1] - t[1] * r1[0]]
    rr = radius_m * radius_m
    c = {
        (i, j): row1[i] * row1[j] + row2[i] * row2[j] - rr * (r3[i] * r3[j])
        for i in range(3)
        for j in range(i, 3)
    }
    return _normalize_entries(c)


def _normalize_entries(c: dict) -> dict:
    """``normalize_conic`` on the entries ``{(i, j): C_ij, i <= j}``, written out."""
    sq = (
        c[0, 0] ** 2
        + c[1, 1] ** 2
        + c[2, 2] ** 2
        + 2.0 * (c[0, 1] ** 2 + c[0, 2] ** 2 + c[1, 2] ** 2)
    )
    eps = _eps(c[0, 0])
    scale = jnp.where(c[0, 0] + c[1, 1] >= 0.0, 1.0, -1.0) / jnp.sqrt(jnp.maximum(sq, eps**2))
    return {key: value * scale for key, value in c.items()}


def pixel_conic_entries(entries: dict, intrinsics: Array) -> dict:
    """``pixel_conic`` on entries (``K^-T C_n K^-1``, normalised), scalar by scalar."""
    k_inv = camera.inverse_intrinsics(intrinsics)
    m = [[k_inv[i, j] for j in range(3)] for i in range(3)]
    full = [[entries[min(i, j), max(i, j)] for j in range(3)] for i in range(3)]
    cm = [[sum(full[k][q] * m[q][j] for q in range(3)) for j in range(3)] for k in range(3)]
    out = {(i, j): sum(m[k][i] * cm[k][j] for k in range(3)) for i in range(3) for j in range(i, 3)}
    return _normalize_entries(out)


def conic_from_entries(entries: dict) -> Array:
    """The symmetric (3, 3) conic from its entries ``{(i, j): C_ij, i <= j}``."""
    e = entries
    return jnp.stack(
        [
            jnp.stack([e[0, 0], e[0, 1], e[0, 2]]),
            jnp.stack([e[0, 1], e[1, 1], e[1, 2]]),
            jnp.stack([e[0, 2], e[1, 2], e[2, 2]]),
        ]
    )


def pixel_conic(conic_normalized: Array, intrinsics: Array) -> Array:
    """Pixel conic ``K^-T C_n K^-1`` (normalised scale)."""
    k_inv = camera.inverse_intrinsics(intrinsics)
    return normalize_conic(k_inv.T @ conic_normalized @ k_inv)


def circle_conic(
    rotation_cam_needle: Array, center_cam_m: Array, radius_m: Array, intrinsics: Array
) -> Array:
    """Pixel conic of the needle circle seen by a camera with intrinsics K."""
    return pixel_conic(
        circle_conic_normalized(rotation_cam_needle, center_cam_m, radius_m), intrinsics
    )


def conic_to_ellipse(conic: Array) -> tuple[Ellipse, Array]:
    """Centre, semi-axes and major-axis angle of a conic.

    Returns:
      (ellipse, is_ellipse): ``is_ellipse`` is False for hyperbolas, parabolas,
      degenerate and imaginary conics; the ellipse fields are then finite but
      meaningless.
    """
    c = normalize_conic(conic)
    (x0, y0, major, minor, theta), valid = ellipse_from_entries(
        {(i, j): c[i, j] for i in range(3) for j in range(i, 3)}
    )
    ellipse = Ellipse(
        center_px=jnp.stack([x0, y0]),
        semi_axes_px=jnp.stack([major, minor]),
        angle_rad=theta,
    )
    return ellipse, valid


def ellipse_from_entries(entries: dict) -> tuple[tuple, Array]:
    """``conic_to_ellipse`` of a NORMALISED conic given by its entries ``{(i, j): C_ij,
    i <= j}``, on scalars: ``((x0, y0, major, minor, angle), is_ellipse)``."""
    e_ = entries
    a, b, cc, d, e, f = e_[0, 0], e_[0, 1], e_[1, 1], e_[0, 2], e_[1, 2], e_[2, 2]
    eps = _eps(a)
    det2 = a * cc - b * b
    ok_det = det2 > 1e3 * eps * (a * a + cc * cc + 2 * b * b)
    det_safe = jnp.where(ok_det, det2, 1.0)
    x0 = (b * e - cc * d) / det_safe
    y0 = (b * d - a * e) / det_safe
    f0 = d * x0 + e * y0 + f  # conic value at the centre
    half_tr = 0.5 * (a + cc)
    disc = _safe_sqrt((0.5 * (a - cc)) ** 2 + b * b)
    lam_small = half_tr - disc
    lam_big = half_tr + disc
    valid = ok_det & (f0 < 0.0) & (lam_small > 0.0)
    lam_small_safe = jnp.where(valid, lam_small, 1.0)
    lam_big_safe = jnp.where(valid, lam_big, 1.0)
    f0_safe = jnp.where(valid, f0, -1.0)
    major = jnp.sqrt(-f0_safe / lam_small_safe)
    minor = jnp.sqrt(-f0_safe / lam_big_safe)
    # Robust major-axis angle (a + c > 0 after normalisation): atan2(-2b, c - a) / 2.
    # relative: a pixel conic's entries are ~1/f^2 after normalisation (1e-6 at f = 1000)
    is_round = (jnp.abs(b) + jnp.abs(cc - a)) <= 10 * eps * (jnp.abs(a) + jnp.abs(cc))
    num = jnp.where(is_round, 0.0, -2.0 * b)
    den = jnp.where(is_round, 1.0, cc - a)
    theta = 0.5 * fastmath.arctan2(num, den)
    theta = jnp.where(theta >= 0.5 * jnp.pi, theta - jnp.pi, theta)
    return (x0, y0, major, minor, theta), valid


def ellipse_to_conic(ellipse: Ellipse) -> Array:
    """Normalised conic of an ellipse given by centre, semi-axes and angle."""
    cth, sth = jnp.cos(ellipse.angle_rad), jnp.sin(ellipse.angle_rad)
    rot = jnp.array([[cth, -sth], [sth, cth]])
    inv_sq = 1.0 / (ellipse.semi_axes_px**2)
    a_mat = rot @ jnp.diag(inv_sq) @ rot.T
    ctr = ellipse.center_px
    top = jnp.concatenate([a_mat, (-a_mat @ ctr)[:, None]], axis=1)
    bottom = jnp.concatenate([-(a_mat @ ctr), (ctr @ a_mat @ ctr - 1.0)[None]])
    return normalize_conic(jnp.concatenate([top, bottom[None]], axis=0))


def sampson_distance(conic: Array, px: Array) -> Array:
    """Signed Sampson (first-order geometric) distance, in pixels, of a pixel to a conic.

    ``f(u) / |grad f(u)|`` with ``f(u) = u^T C u``; equals the paper's EM residual
    divided by its derived standard deviation, times sigma (scale-invariant).
    """
    u = jnp.concatenate([px, jnp.ones((1,), px.dtype)])
    cu = conic @ u
    f = u @ cu
    grad = 2.0 * cu[:2]
    g2 = jnp.sum(grad * grad)
    g_safe = jnp.sqrt(jnp.maximum(g2, _eps(conic) ** 2))
    return f / g_safe


def sampson_distance_normalized(
    conic_normalized: Array, point_normalized: Array, intrinsics: Array
) -> Array:
    """Sampson distance in PIXELS of a point given in normalised image coordinates.

    Numerically preferable to :func:`sampson_distance` in float32 for HD images: the
    quadratic terms stay O(1).  ``grad_px = A^T grad_m`` with ``A = d m / d u``.
    """
    c = conic_normalized
    entries = {(i, j): c[i, j] for i in range(3) for j in range(i, 3)}
    return sampson_distance_from_entries(
        entries, point_normalized[0], point_normalized[1], intrinsics
    )


def sampson_distance_from_entries(
    entries: dict, x_normalized: Array, y_normalized: Array, intrinsics: Array
) -> Array:
    """:func:`sampson_distance_normalized` from the conic's entries ``{(i, j): C_ij,
    i <= j}`` and the point's two coordinates (scalar by scalar: fuses under vmap)."""
    c, x, y = entries, x_normalized, y_normalized
    # C m with m = (x, y, 1).
    cm0 = c[0, 0] * x + c[0, 1] * y + c[0, 2]
    cm1 = c[0, 1] * x + c[1, 1] * y + c[1, 2]
    cm2 = c[0, 2] * x + c[1, 2] * y + c[2, 2]
    f = x * cm0 + y * cm1 + cm2
    gm0, gm1 = 2.0 * cm0, 2.0 * cm1
    fx, s, fy = intrinsics[0, 0], intrinsics[0, 1], intrinsics[1, 1]
    # m_x = (u - cx - s m_y) / fx, m_y = (v - cy) / fy  =>  A = [[1/fx, -s/(fx fy)], [0, 1/fy]]
    gu = gm0 / fx
    gv = -gm0 * s / (fx * fy) + gm1 / fy
    g2 = gu * gu + gv * gv
    g_safe = jnp.sqrt(jnp.maximum(g2, _eps(c[0, 0]) ** 2))
    return f / g_safe


def arc_distance_px(
    rotation_cam_needle: Array,
    center_cam_m: Array,
    radius_m: Array,
    arc_rad: Array,
    intrinsics: Array,
    px: Array,
    num_coarse: int = 9,
    gauss_newton_steps: int = 3,
) -> Array:
    """Distance (px) from a pixel to the projected needle ARC (not the whole ellipse).

    A coarse search over ``num_coarse`` projected arc samples picks the start angle,
    then safeguarded steps on the arc angle, clamped to ``[0, arc]``, refine it from two
    starts (the closest sample, and the closest coarse local minimum away from it):
    each step keeps the best of (no move, Gauss-Newton, Newton, half a Newton step) so
    the distance never grows (plain Gauss-Newton overshoots and oscillates beside the
    tight ends of thin ellipses; Newton overshoots on long, nearly straight arcs).
    Within ~1e-3 px of a dense brute-force search, and edge-on too (no back-projection
    to the plane): for needle planes within 3 deg of the line of sight, where the image
    arc folds back on itself, 0.2 % of pixels near the arc are off by more than 0.01 px,
    at worst 0.18 px (``tests/test_conic.py``; a larger ``num_coarse`` closes that:
    0.001 px at 13).  A detection beside the unseen part of the ellipse is far from the
    arc and is not rewarded.

    Args:
      px: (2,) pixel, or (K, 2) pixels sharing the projection work.

    Returns:
      () or (K,) distances in pixels (>= 0).

    Derivatives (a custom JVP, so forward and reverse mode): the distance's derivative
    at the found arc angle, with the angle held fixed.  The angle minimises the
    distance, so its own derivative drops out (envelope theorem; exact at a converged
    interior minimum, and at the ends, where the clamped angle is ``0`` or ``arc``, the
    end's own motion is kept).  Differentiating through the search instead gives the
    same derivatives (both match central differences to 1e-5 relative in
    ``tests/test_conic.py``) from about twice the compiled code (the initialisation's
    window Jacobian: 27.6k against 12.5k lines of optimised HLO).
    """
    single = px.ndim == 1
    pts = px[None] if single else px
    dist = _arc_distance(
        num_coarse,
        gauss_newton_steps,
        rotation_cam_needle,
        center_cam_m,
        radius_m,
        arc_rad,
        intrinsics,
        pts,
    )
    return dist[0] if single else dist


def _arc_point_px(rotation_cam_needle, center_cam_m, radius_m, intrinsics, phi):
    """Pixels of the circle points at angles ``phi`` (any shape), written out
    elementwise (no batched (3, 3) products under vmap):
    ``p(phi) = r cos(phi) r1 + r sin(phi) r2 + t``."""
    r1 = radius_m * rotation_cam_needle[:, 0]
    r2 = radius_m * rotation_cam_needle[:, 1]
    sin_phi, cos_phi = fastmath.sin_cos(phi)
    p_cam = cos_phi[..., None] * r1 + sin_phi[..., None] * r2 + center_cam_m
    return camera.project(p_cam, intrinsics)[0]


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _arc_distance(num_coarse, gauss_newton_steps, *arrays):
    """(K,) distances; ``arrays``: rotation, centre, radius, arc, intrinsics, (K, 2) px."""
    return _arc_search(num_coarse, gauss_newton_steps, *arrays)[0]


@_arc_distance.defjvp
def _arc_distance_jvp(num_coarse, gauss_newton_steps, primals, tangents):
    dist, phi = _arc_search(num_coarse, gauss_newton_steps, *primals)
    arc_rad = primals[3]
    at_tip_end = phi >= arc_rad  # clamped there: the end itself moves with arc_rad

    def at_fixed_angle(rotation_cam_needle, center_cam_m, radius_m, arc_rad, intrinsics, pts):
        angle = jnp.where(at_tip_end, arc_rad, phi)
        uv = _arc_point_px(rotation_cam_needle, center_cam_m, radius_m, intrinsics, angle)
        return _safe_sqrt(jnp.sum((uv - pts) ** 2, axis=-1))

    _, dist_dot = jax.jvp(at_fixed_angle, primals, tangents)
    return dist, dist_dot


def _arc_search(
    num_coarse,
    gauss_newton_steps,
    rotation_cam_needle,
    center_cam_m,
    radius_m,
    arc_rad,
    intrinsics,
    pts,
):
    """(K,) distances and the (K,) arc angles of the closest points found.

    Written on scalars (3-vectors as their components, the coarse samples and the two
    starts written out; ``lax.scan`` over the K pixels and ``fori_loop`` over the
    steps keep the compiled code small): under ``vmap`` every operation is then a
    loop over the particles alone, vectorised; with the small (K, S, 3) axes
    innermost the same search ran 5-10x slower on the CPU.
    """
    r1 = [radius_m * rotation_cam_needle[i, 0] for i in range(3)]
    r2 = [radius_m * rotation_cam_needle[i, 1] for i in range(3)]
    t = [center_cam_m[i] for i in range(3)]
    k00, k01, k11 = intrinsics[0, 0], intrinsics[0, 1], intrinsics[1, 1]

    def circle_point(sin_phi, cos_phi):
        return [cos_phi * r1[i] + sin_phi * r2[i] + t[i] for i in range(3)]

    def arc_pixel(phi):
        sin_phi, cos_phi = fastmath.sin_cos(phi)
        return camera.project_components(circle_point(sin_phi, cos_phi), intrinsics)[0]

    step_scale = arc_rad / (num_coarse - 1)
    angles = jnp.linspace(0.0, 1.0, num_coarse) * arc_rad
    samples = [arc_pixel(angles[s]) for s in range(num_coarse)]

    def step(pu, pv, phi):
        """One safeguarded step from ``phi``: the best of (no move, Gauss-Newton,
        Newton, half a Newton step); returns (dist2, phi)."""
        sin_phi, cos_phi = fastmath.sin_cos(phi)
        p_cam = circle_point(sin_phi, cos_phi)
        dp_cam = [-sin_phi * r1[i] + cos_phi * r2[i] for i in range(3)]
        ddp_cam = [t[i] - p_cam[i] for i in range(3)]  # second derivative
        z = jnp.where(p_cam[2] > camera.MIN_DEPTH_M, p_cam[2], 1.0)
        u, v = camera.project_components(p_cam, intrinsics)[0]
        # First and second derivatives of (x/z, y/z) w.r.t. phi.
        dx = (dp_cam[0] * z - p_cam[0] * dp_cam[2]) / (z * z)
        dy = (dp_cam[1] * z - p_cam[1] * dp_cam[2]) / (z * z)
        dz = dp_cam[2]
        ddx = (ddp_cam[0] * z - p_cam[0] * ddp_cam[2]) / (z * z) - 2.0 * dz * dx / z
        ddy = (ddp_cam[1] * z - p_cam[1] * ddp_cam[2]) / (z * z) - 2.0 * dz * dy / z
        du = k00 * dx + k01 * dy
        dv = k11 * dy
        ddu = k00 * ddx + k01 * ddy
        ddv = k11 * ddy
        res_u, res_v = u - pu, v - pv
        jtj = du * du + dv * dv
        jtr = du * res_u + dv * res_v
        hess = jtj + ddu * res_u + ddv * res_v
        gn = -jtr / jnp.maximum(jtj, _eps(jtj))
        # Where the distance is locally concave in phi, try a full step downhill instead.
        newton = jnp.where(
            hess > 0.0, -jtr / jnp.where(hess > 0.0, hess, 1.0), -jnp.sign(jtr) * step_scale
        )
        newton = jnp.clip(newton, -step_scale, step_scale)
        dist2, best = res_u * res_u + res_v * res_v, phi  # staying put is the fallback
        for delta in (jnp.clip(gn, -step_scale, step_scale), newton, 0.5 * newton):
            cand = jnp.clip(phi + delta, 0.0, arc_rad)
            cu, cv = arc_pixel(cand)
            cost = (cu - pu) ** 2 + (cv - pv) ** 2
            better = cost < dist2
            best = jnp.where(better, cand, best)
            dist2 = jnp.where(better, cost, dist2)
        return dist2, best

    def one_pixel(_, px):
        pu, pv = px[0], px[1]
        d2 = [(pu - su) ** 2 + (pv - sv) ** 2 for su, sv in samples]
        # Two starts: the closest coarse sample, and the closest local minimum of the
        # coarse distances not next to it (another basin: a point beside a tight bend
        # of the image arc, as for a needle seen nearly edge-on, whose image folds back
        # on itself, has two); without one, the second closest sample (the basin's
        # other side).
        best, first = d2[0], jnp.zeros((), jnp.int32)
        for s in range(1, num_coarse):
            better = d2[s] < best
            best, first = jnp.where(better, d2[s], best), jnp.where(better, s, first)
        best2, second = jnp.full_like(best, jnp.inf), jnp.zeros((), jnp.int32)
        near2, near = jnp.full_like(best, jnp.inf), jnp.zeros((), jnp.int32)
        for s in range(num_coarse):
            local_min = (s == 0 or d2[s] <= d2[s - 1]) & (
                s == num_coarse - 1 or d2[s] <= d2[min(s + 1, num_coarse - 1)]
            )
            better = (jnp.abs(s - first) > 1) & local_min & (d2[s] < best2)
            best2, second = jnp.where(better, d2[s], best2), jnp.where(better, s, second)
            closer = (s != first) & (d2[s] < near2)
            near2, near = jnp.where(closer, d2[s], near2), jnp.where(closer, s, near)
        other = jnp.isfinite(best2)
        best2, second = jnp.where(other, best2, near2), jnp.where(other, second, near)

        def refine(_, carry):
            (_, phi_a), (_, phi_b) = carry
            return step(pu, pv, phi_a), step(pu, pv, phi_b)

        starts = (
            (best, first.astype(best.dtype) * step_scale),
            (best2, second.astype(best.dtype) * step_scale),
        )
        (dist2_a, phi_a), (dist2_b, phi_b) = lax.fori_loop(0, gauss_newton_steps, refine, starts)
        first_wins = dist2_a <= dist2_b
        dist = _safe_sqrt(jnp.minimum(dist2_a, dist2_b))
        return None, (dist, jnp.where(first_wins, phi_a, phi_b))

    _, (dists, phis) = lax.scan(one_pixel, None, pts)
    return dists, phis
