"""Pose of the needle circle from its image ellipse (initialisation, Pose baseline).

A circle of known radius seen as an ellipse has exactly two poses that explain the
ellipse (Safaee-Rad et al. 1992; Chen et al. 2004).  This module computes both,
resolves the roll about the normal from the tail pixel and the side (which way the
arc runs) from the tip and body pixels, and scores the candidates of all cameras of
a rig by their reprojection cost so that stereo picks the consistent one.  Without an
ellipse (fewer than five points in every camera) a stereo rig still gives candidates:
the tail and tip triangulated, and the circle turned about their chord
(``chord_pose_candidates``).

Functions act on one conic / one frame; vmap over batches at the call site.  All are
jit-, vmap- and grad-safe (``jnp.linalg.eigh`` only, closed-form 3x3 algebra) and never
return NaN: failures show up in the ``ok`` flags and the numeric fields then hold a
finite default.  See ``shared/notes/geometry.md`` for the formulas.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import camera, so3
from jaxneedle.geometry.conic import (
    arc_distance_px,
    circle_conic_normalized,
    sampson_distance_normalized,
)
from jaxneedle.geometry.ellipse_fit import (
    STATUS_OK,
    adjugate_and_det,
    fit_ellipse_direct,
    fit_ellipse_fitzgibbon,
)
from jaxneedle.needle import needle_points


def _eps(x: Array) -> float:
    return float(jnp.finfo(x.dtype).eps)


def _safe_sqrt(x: Array) -> Array:
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _safe_normalize(v: Array, fallback: Array) -> tuple[Array, Array]:
    n2 = jnp.sum(v * v)
    ok = n2 > _eps(v) ** 2
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1.0)), fallback), ok


def _check_shape(name: str, x: Array, shape: tuple[int, ...]) -> None:
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(x.shape)}")


def circle_from_conic(
    conic: Array, intrinsics: Array, radius_m: Array
) -> tuple[Array, Array, Array]:
    """The two poses of a circle of radius ``radius_m`` that project to ``conic``.

    The viewing cone ``Q = K^T C K`` is eigen-decomposed (symmetric ``eigh``), its sign
    chosen so that two eigenvalues are positive, and ordered ``l1 >= l2 > 0 > l3``
    with eigenvectors ``V = [v1 v2 v3]``.  With ``g = sqrt((l2 - l3) / (l1 - l3))`` and
    ``h = sqrt((l1 - l2) / (l1 - l3))``, for ``s = +1, -1``::

        n = V [s h, 0, g],   c = r / sqrt(-l1 l3) V [s l3 h, 0, l1 g].

    Centres are returned with ``z > 0`` and normals oriented towards the camera
    (``n . c < 0``).  For a fronto-parallel circle (``l1 == l2``) the two candidates
    coincide.

    Args:
      conic: (3, 3) symmetric pixel conic (any scale or sign).
      intrinsics: (3, 3) pinhole K.
      radius_m: () circle radius (m).

    Returns:
      normals_cam: (2, 3) unit plane normals in the camera frame.
      centers_cam: (2, 3) circle centres in the camera frame (m).
      ok: () bool, False when the conic is not the image of a circle in front of the
        camera (wrong eigenvalue signature, non-finite input); the outputs are then a
        finite default (a circle 1 m ahead facing the camera).

    Raises:
      ValueError: on bad shapes.
    """
    conic = jnp.asarray(conic)
    intrinsics = jnp.asarray(intrinsics, conic.dtype)
    _check_shape("conic", conic, (3, 3))
    _check_shape("intrinsics", intrinsics, (3, 3))
    radius_m = jnp.asarray(radius_m, conic.dtype)
    eps = _eps(conic)

    cone = intrinsics.T @ (0.5 * (conic + conic.T)) @ intrinsics
    cone_norm = jnp.sqrt(jnp.sum(cone * cone))
    finite_in = jnp.isfinite(cone_norm) & (cone_norm > 0.0)
    cone = jnp.where(
        finite_in, cone / jnp.where(finite_in, cone_norm, 1.0), jnp.eye(3, dtype=conic.dtype)
    )
    w, vecs = jnp.linalg.eigh(cone)  # ascending
    positive = w[1] > 0.0  # two positive eigenvalues already
    lam = jnp.where(positive, w[::-1], -w)  # l1 >= l2 >= l3
    vmat = jnp.where(positive, vecs[:, ::-1], vecs)
    l1, l2, l3 = lam[0], lam[1], lam[2]
    tol = 100.0 * eps
    ok = finite_in & (l2 > tol) & (l3 < -tol)
    l1s = jnp.where(ok, l1, 2.0)
    l2s = jnp.where(ok, l2, 1.0)
    l3s = jnp.where(ok, l3, -1.0)
    span = l1s - l3s
    g = _safe_sqrt((l2s - l3s) / span)
    h = _safe_sqrt((l1s - l2s) / span)
    depth = radius_m / jnp.sqrt(-l1s * l3s)

    signs = jnp.array([1.0, -1.0], conic.dtype)
    zero = jnp.zeros_like(signs)
    n_eig = jnp.stack([signs * h, zero, jnp.broadcast_to(g, signs.shape)], axis=-1)
    c_eig = jnp.stack([signs * l3s * h, zero, jnp.broadcast_to(l1s * g, signs.shape)], axis=-1)
    normals = n_eig @ vmat.T  # (2, 3)
    centers = depth * (c_eig @ vmat.T)
    centers = jnp.where(centers[:, 2:3] < 0.0, -centers, centers)
    towards = jnp.sum(normals * centers, axis=-1, keepdims=True) < 0.0
    normals = jnp.where(towards, normals, -normals)

    ok = ok & jnp.all(jnp.isfinite(normals)) & jnp.all(jnp.isfinite(centers))
    ok = ok & jnp.all(centers[:, 2] > camera.MIN_DEPTH_M)
    default_n = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], conic.dtype), (2, 3))
    default_c = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], conic.dtype), (2, 3))
    normals = jnp.where(ok, jnp.where(jnp.isfinite(normals), normals, 0.0), default_n)
    centers = jnp.where(ok, jnp.where(jnp.isfinite(centers), centers, 0.0), default_c)
    return normals, centers, ok


def _back_project(
    px: Array, intrinsics: Array, normal: Array, center: Array
) -> tuple[Array, Array]:
    """Intersection of the ray through ``px`` with the plane (normal, centre)."""
    m = camera.normalized_from_pixel(px, intrinsics)
    ray = jnp.concatenate([m, jnp.ones((1,), px.dtype)])
    denom = normal @ ray
    ok = jnp.abs(denom) > 1e3 * _eps(px) * jnp.sqrt(ray @ ray)
    point = ray * ((normal @ center) / jnp.where(ok, denom, 1.0))
    ok = ok & (point[2] > 0.0)
    return point, ok


def _clamped_arc_residual2(
    px: Array, rotation: Array, center: Array, radius_m: Array, arc_rad: Array, intrinsics: Array
) -> Array:
    """Squared px residual of (M, 2) pixels to the arc, via the needle plane.

    Each pixel is back-projected onto the candidate's plane, its needle-frame angle
    clamped to ``[0, arc]`` (nearest end) and reprojected.  Exact (zero) for pixels on
    the arc, large for pixels on the unseen part of the circle.  Pixels whose ray misses
    the plane contribute 0 (no evidence).  Cheap (no search); used for the side choice.
    """
    normal = rotation[:, 2]
    points, ok = jax.vmap(_back_project, in_axes=(0, None, None, None))(
        px, intrinsics, normal, center
    )
    local = (points - center) @ rotation  # needle frame
    r2 = local[:, 0] ** 2 + local[:, 1] ** 2
    ok = ok & (r2 > _eps(px) * radius_m * radius_m)
    phi = jnp.arctan2(jnp.where(ok, local[:, 1], 0.0), jnp.where(ok, local[:, 0], 1.0))
    phi = jnp.where(phi < 0.0, phi + 2.0 * jnp.pi, phi)
    nearer_tip = (phi - arc_rad) < (2.0 * jnp.pi - phi)
    phi = jnp.where(phi <= arc_rad, phi, jnp.where(nearer_tip, arc_rad, 0.0))
    pred, in_front = camera.project(needle_points(radius_m, phi) @ rotation.T + center, intrinsics)
    res2 = jnp.sum((pred - px) ** 2, axis=-1)
    return jnp.where(ok & in_front, res2, 0.0)


def _project_one(point_cam: Array, intrinsics: Array) -> tuple[Array, Array]:
    return camera.project(point_cam, intrinsics)


def needle_pose_candidates(
    conic: Array,
    intrinsics: Array,
    radius_m: Array,
    arc_rad: Array,
    tail_px: Array,
    tip_px: Array,
    tip_valid: Array,
    body_px: Array | None = None,
    body_valid: Array | None = None,
) -> tuple[Array, Array, Array]:
    """Full needle poses (roll and side resolved) for the two circles of a conic.

    For each circle of :func:`circle_from_conic`:

    * roll: the tail pixel is back-projected onto the circle's plane and the needle x
      axis is the normalised in-plane direction from the centre to that point (the tail
      sits at angle 0);
    * side: the needle z axis is ``+n`` or ``-n`` (``n`` faces the camera); the side
      whose predicted tip (angle ``arc``) and body (distance to the projected ARC) best
      match the valid tip / body pixels wins.  With no usable evidence (tip invalid and
      no body points, or a half circle with only the tip, where both sides put the tip
      on the same pixel) the tie goes to ``z = +n``, i.e. the needle normal pointing
      towards the camera.

    Both candidates reproduce the conic exactly (up to the fit of the tail onto it).

    Args:
      conic: (3, 3) pixel conic of the needle's ellipse.
      intrinsics: (3, 3) K.
      radius_m: () needle radius (m).
      arc_rad: () needle arc, tail to tip (rad).
      tail_px: (2,) tail pixel (required).
      tip_px: (2,) tip pixel.
      tip_valid: () bool.
      body_px: optional (M, 2) body pixels (place on the arc unknown).
      body_valid: optional (M,) bool.

    Returns:
      rotation_cam_needle: (2, 3, 3).
      center_cam: (2, 3) m.
      ok: (2,) bool (False: no circle, tail ray parallel to the plane, ...).

    Raises:
      ValueError: on bad shapes.
    """
    conic = jnp.asarray(conic)
    dtype = conic.dtype
    intrinsics = jnp.asarray(intrinsics, dtype)
    tail_px = jnp.asarray(tail_px, dtype)
    tip_px = jnp.asarray(tip_px, dtype)
    tip_valid = jnp.asarray(tip_valid, bool)
    _check_shape("tail_px", tail_px, (2,))
    _check_shape("tip_px", tip_px, (2,))
    _check_shape("tip_valid", tip_valid, ())
    if (body_px is None) != (body_valid is None):
        raise ValueError("body_px, body_valid: expected both or neither")
    if body_px is not None:
        body_px = jnp.asarray(body_px, dtype)
        body_valid = jnp.asarray(body_valid, bool)
        if body_px.ndim != 2 or body_px.shape[-1] != 2:
            raise ValueError(f"body_px: expected shape (M, 2), got {body_px.shape}")
        _check_shape("body_valid", body_valid, body_px.shape[:1])
    radius_m = jnp.asarray(radius_m, dtype)
    arc_rad = jnp.asarray(arc_rad, dtype)

    normals, centers, ok_circle = circle_from_conic(conic, intrinsics, radius_m)
    tip_needle = needle_points(radius_m, arc_rad)

    def one(normal: Array, center: Array) -> tuple[Array, Array, Array]:
        tail_cam, ok_tail = _back_project(tail_px, intrinsics, normal, center)
        radial = tail_cam - center
        radial = radial - (radial @ normal) * normal
        fallback = jnp.array([1.0, 0.0, 0.0], dtype)
        x_axis, ok_x = _safe_normalize(radial, fallback)

        def rotation(side: Array) -> Array:
            z_axis = side * normal
            y_axis = jnp.cross(z_axis, x_axis)
            return jnp.stack([x_axis, y_axis, z_axis], axis=1)

        def side_cost(rot: Array) -> Array:
            tip_pred, tip_front = _project_one(rot @ tip_needle + center, intrinsics)
            tip_res = jnp.sum((tip_pred - tip_px) ** 2)
            cost = jnp.where(tip_valid & tip_front, tip_res, 0.0)
            if body_px is not None:
                res2 = _clamped_arc_residual2(body_px, rot, center, radius_m, arc_rad, intrinsics)
                cost = cost + jnp.sum(jnp.where(body_valid, res2, 0.0))
            return cost

        rot_plus = rotation(jnp.ones((), dtype))
        rot_minus = rotation(-jnp.ones((), dtype))
        cost_plus = side_cost(rot_plus)
        cost_minus = side_cost(rot_minus)
        scale = 1.0 + jnp.abs(cost_plus) + jnp.abs(cost_minus)
        use_minus = cost_minus < cost_plus - 1e3 * _eps(conic) * scale
        rot = jnp.where(use_minus, rot_minus, rot_plus)
        return rot, center, ok_tail & ok_x

    rots, ctrs, ok_roll = jax.vmap(one)(normals, centers)
    ok = ok_circle & ok_roll
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (2, 3, 3))
    rots = jnp.where(ok[:, None, None], rots, eye)
    return rots, ctrs, ok


def _candidate_cost(
    rotation_ref: Array,
    center_ref: Array,
    intrinsics: Array,
    extrinsics: Array,
    radius_m: Array,
    arc_rad: Array,
    tail_px: Array,
    tail_valid: Array,
    tip_px: Array,
    tip_valid: Array,
    body_px: Array,
    body_valid: Array,
    body_cost: str,
) -> Array:
    """Reprojection cost (px^2) of one candidate in one camera (inf if behind it)."""
    r_ext, t_ext = extrinsics[:3, :3], extrinsics[:3, 3]
    rot_cam = r_ext @ rotation_ref
    ctr_cam = r_ext @ center_ref + t_ext
    ends = needle_points(radius_m, jnp.stack([jnp.zeros_like(arc_rad), arc_rad]))
    ends_px, in_front = camera.project(ends @ rot_cam.T + ctr_cam, intrinsics)
    res_tail = jnp.sum((ends_px[0] - tail_px) ** 2)
    res_tip = jnp.sum((ends_px[1] - tip_px) ** 2)
    cost = jnp.where(tail_valid, res_tail, 0.0) + jnp.where(tip_valid, res_tip, 0.0)
    behind = (tail_valid & ~in_front[0]) | (tip_valid & ~in_front[1])
    if body_cost == "sampson":
        conic_n = circle_conic_normalized(rot_cam, ctr_cam, radius_m)
        body_n = camera.normalized_from_pixel(body_px, intrinsics)
        dist = jax.vmap(sampson_distance_normalized, in_axes=(None, 0, None))(
            conic_n, body_n, intrinsics
        )
    else:
        dist = arc_distance_px(rot_cam, ctr_cam, radius_m, arc_rad, intrinsics, body_px)
    cost = cost + jnp.sum(jnp.where(body_valid, dist * dist, 0.0))
    return jnp.where(behind, jnp.inf, cost)


def _rig_cost(
    rotation_ref, center_ref, intrinsics, extrinsics, radius_m, arc_rad, detections, body_cost
):
    """``_candidate_cost`` summed over the C cameras of a rig; ``detections``: the
    frame's (tail_px, tail_valid, tip_px, tip_valid, body_px, body_valid)."""
    costs = jax.vmap(
        _candidate_cost, in_axes=(None, None, 0, 0, None, None, 0, 0, 0, 0, 0, 0, None)
    )(rotation_ref, center_ref, intrinsics, extrinsics, radius_m, arc_rad, *detections, body_cost)
    return jnp.sum(costs)


def pose_candidates_from_frame(
    intrinsics: Array,
    extrinsics: Array,
    radius_m: Array,
    arc_rad: Array,
    tail_px: Array,
    tail_valid: Array,
    tip_px: Array,
    tip_valid: Array,
    body_px: Array,
    body_valid: Array,
    fit: str = "direct",
    body_cost: str = "sampson",
) -> tuple[Array, Array, Array]:
    """Needle pose candidates of one frame of a C-camera rig, scored across all cameras.

    For every camera with a valid tail and >= 5 valid points (tail + tip + body), an
    ellipse is fitted to those points, its two circle poses are completed by
    :func:`needle_pose_candidates` and expressed in the reference frame.  Every
    candidate is then scored in ALL cameras::

        score = sum_c [ |tail_c - proj(tail)|^2 + |tip_c - proj(tip)|^2
                        + sum_i d(body_ci)^2 ]        (valid detections only)

    with ``d`` the Sampson distance to the candidate's projected ellipse
    (``body_cost="sampson"``) or the distance to its projected ARC (``"arc"``).
    Lower is better; invalid candidates (camera without a fit, candidate behind a
    camera that saw the tail / tip) score ``+inf``.

    Args:
      intrinsics: (C, 3, 3).
      extrinsics: (C, 4, 4), ``x_cam = T x_ref``.
      radius_m, arc_rad: () needle radius (m) and arc (rad).
      tail_px, tip_px: (C, 2); tail_valid, tip_valid: (C,) bool.
      body_px: (C, M, 2); body_valid: (C, M) bool.
      fit: "direct" (:func:`fit_ellipse_direct`) or "fitzgibbon" (static).
      body_cost: "sampson" or "arc" (static).

    Returns:
      poses_ref: (2C, 6) ``[b (m), axis-angle of R_ref_needle (rad)]``, candidate
        ``2 c + k`` is circle ``k`` of camera ``c``; zeros where not ok.
      score: (2C,) px^2, ``+inf`` where not ok.
      ok: (2C,) bool.

    Raises:
      ValueError: on bad shapes or unknown options.
    """
    if fit not in ("direct", "fitzgibbon"):
        raise ValueError(f"fit: expected 'direct' or 'fitzgibbon', got {fit!r}")
    if body_cost not in ("sampson", "arc"):
        raise ValueError(f"body_cost: expected 'sampson' or 'arc', got {body_cost!r}")
    intrinsics = jnp.asarray(intrinsics)
    dtype = intrinsics.dtype if jnp.issubdtype(intrinsics.dtype, jnp.floating) else float
    intrinsics = intrinsics.astype(dtype)
    dtype = intrinsics.dtype
    if intrinsics.ndim != 3 or intrinsics.shape[1:] != (3, 3):
        raise ValueError(f"intrinsics: expected shape (C, 3, 3), got {intrinsics.shape}")
    num_cams = intrinsics.shape[0]
    extrinsics = jnp.asarray(extrinsics, dtype)
    tail_px = jnp.asarray(tail_px, dtype)
    tip_px = jnp.asarray(tip_px, dtype)
    body_px = jnp.asarray(body_px, dtype)
    tail_valid = jnp.asarray(tail_valid, bool)
    tip_valid = jnp.asarray(tip_valid, bool)
    body_valid = jnp.asarray(body_valid, bool)
    _check_shape("extrinsics", extrinsics, (num_cams, 4, 4))
    _check_shape("tail_px", tail_px, (num_cams, 2))
    _check_shape("tip_px", tip_px, (num_cams, 2))
    _check_shape("tail_valid", tail_valid, (num_cams,))
    _check_shape("tip_valid", tip_valid, (num_cams,))
    if body_px.ndim != 3 or body_px.shape[0] != num_cams or body_px.shape[2] != 2:
        raise ValueError(f"body_px: expected shape ({num_cams}, M, 2), got {body_px.shape}")
    _check_shape("body_valid", body_valid, body_px.shape[:2])
    radius_m = jnp.asarray(radius_m, dtype)
    arc_rad = jnp.asarray(arc_rad, dtype)
    fit_fn = fit_ellipse_direct if fit == "direct" else fit_ellipse_fitzgibbon

    def per_camera(k_mat, e_mat, tail, t_ok, tip, p_ok, body, b_ok):
        pts = jnp.concatenate([tail[None], tip[None], body], axis=0)
        pts_ok = jnp.concatenate([t_ok[None], p_ok[None], b_ok], axis=0)
        ell = fit_fn(pts, pts_ok)
        rots, ctrs, ok = needle_pose_candidates(
            ell.conic, k_mat, radius_m, arc_rad, tail, tip, p_ok, body, b_ok
        )
        ok = ok & (ell.status == STATUS_OK) & t_ok
        r_ext, t_ext = e_mat[:3, :3], e_mat[:3, 3]
        rot_ref = jnp.einsum("ji,kjl->kil", r_ext, rots)  # R_ext^T R_cam
        ctr_ref = (ctrs - t_ext) @ r_ext  # R_ext^T (c - t)
        return rot_ref, ctr_ref, ok

    rot_ref, ctr_ref, ok = jax.vmap(per_camera)(
        intrinsics, extrinsics, tail_px, tail_valid, tip_px, tip_valid, body_px, body_valid
    )
    rot_ref = rot_ref.reshape(2 * num_cams, 3, 3)
    ctr_ref = ctr_ref.reshape(2 * num_cams, 3)
    ok = ok.reshape(2 * num_cams)

    detections = (tail_px, tail_valid, tip_px, tip_valid, body_px, body_valid)
    score = jax.vmap(
        lambda rot, ctr: _rig_cost(
            rot, ctr, intrinsics, extrinsics, radius_m, arc_rad, detections, body_cost
        )
    )(rot_ref, ctr_ref)
    ok = ok & jnp.isfinite(score)
    score = jnp.where(ok, score, jnp.inf)
    omega = jax.vmap(so3.log)(rot_ref)
    poses = jnp.concatenate([ctr_ref, omega], axis=-1)
    poses = jnp.where(ok[:, None] & jnp.isfinite(poses), poses, 0.0)
    return poses, score, ok


def triangulate_point(
    px: Array, valid: Array, intrinsics: Array, extrinsics: Array
) -> tuple[Array, Array]:
    """The reference-frame point closest (least squares) to the rays of its pixels.

    Minimises ``sum_c |(I - d_c d_c^T)(X - o_c)|^2`` over the cameras that saw it (ray
    ``o_c + s d_c``, unit ``d_c``): the midpoint triangulation, solved in closed form
    (adjugate, no LAPACK call under ``vmap``).

    Args:
      px: (C, 2) pixels; valid: (C,) bool; intrinsics (C, 3, 3); extrinsics (C, 4, 4).

    Returns:
      (point (3,), ok () bool: at least two cameras with rays that are not parallel,
      and the point in front of every camera that saw it)
    """
    dtype = px.dtype
    r_ext, t_ext = extrinsics[:, :3, :3], extrinsics[:, :3, 3]
    m = jax.vmap(camera.normalized_from_pixel)(px, intrinsics)  # (C, 2)
    ray_cam = jnp.concatenate([m, jnp.ones(m.shape[:-1] + (1,), dtype)], axis=-1)
    d = jnp.einsum("cji,cj->ci", r_ext, ray_cam)  # R^T ray
    d = d / jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True))
    origin = -jnp.einsum("cji,cj->ci", r_ext, t_ext)  # -R^T t
    w = valid.astype(dtype)
    proj = jnp.eye(3, dtype=dtype) - d[:, :, None] * d[:, None, :]  # (C, 3, 3)
    a = jnp.einsum("c,cij->ij", w, proj)
    rhs = jnp.einsum("c,cij,cj->i", w, proj, origin)
    adj, det = adjugate_and_det(a)
    # Two rays at an angle t give det = 2 sin(t)^2 (the paper rig: 0.02).  Parallel rays
    # give float32 round-off, up to 2e-6 seen: below 1e-5 (t under 0.13 deg) the depth
    # counts as not determined.
    ok = (jnp.sum(w) >= 2.0) & (jnp.abs(det) > 1e-5)
    point = (adj @ rhs) / jnp.where(ok, det, 1.0)
    depth = jnp.einsum("cij,j->ci", r_ext, point) + t_ext  # (C, 3)
    ok = ok & jnp.all(jnp.where(valid, depth[:, 2] > camera.MIN_DEPTH_M, True))
    return jnp.where(ok, point, 0.0), ok


#: Rotations about the tail-tip chord tried by ``chord_pose_candidates`` (2 deg apart:
#: the Sampson cost of a thin ellipse changes fast with the angle, and with 24 the best
#: grid angle was not the true pose's neighbour in 10 % of noise-free stereo frames with
#: one body point per camera, with 180 in 0.8 %; ``tests/test_circle_pose.py``).
CHORD_ANGLES = 180


def chord_pose_candidates(
    intrinsics: Array,
    extrinsics: Array,
    radius_m: Array,
    arc_rad: Array,
    tail_px: Array,
    tail_valid: Array,
    tip_px: Array,
    tip_valid: Array,
    body_px: Array,
    body_valid: Array,
    num_angles: int = CHORD_ANGLES,
) -> tuple[Array, Array, Array]:
    """Two needle pose candidates from the triangulated tail and tip (no ellipse fit).

    For a frame in which no camera sees the five points an ellipse fit needs, but two
    cameras see both the tail and the tip (a rig that drops body points).  The tail and
    the tip are triangulated (``triangulate_point``); every circle of radius
    ``radius_m`` whose arc of ``arc_rad`` runs from one to the other is the chord's
    circle turned by an angle ``psi`` about the chord.  ``num_angles`` values of
    ``psi`` are scored by all cameras' reprojection cost (``_candidate_cost``: tail,
    tip, and the body points' Sampson distances to the projected ellipse), and the best
    grid angle and the best other local minimum are returned (a half circle turned by
    pi about its chord has the same ellipse, and a body point seen by one camera
    leaves two angles).  They are starting points: the caller refines them with
    arc-aware residuals (``initialise.refine_pose``).  (Not the side choice's plane
    back-projection, ``_clamped_arc_residual2``: it scores a pixel whose ray misses the
    plane as 0, and as the plane turns about the chord some ray does.)

    The chord's circle: centre ``b = m + r cos(arc / 2) (z x c)``, with ``m`` the
    chord's midpoint, ``c`` its direction and ``z`` the needle normal (``z . c = 0``);
    tail ``m - r sin(arc / 2) c`` (the triangulated chord's length is not imposed),
    ``x = (tail - b) / r``, ``y = z x x``.

    Returns:
      poses_ref: (2, 6) ``[b (m), axis-angle of R_ref_needle (rad)]`` (zeros where not
        ok); score: (2,) px^2 (``+inf`` where not ok); ok: (2,) bool (both False
        without a triangulated tail and tip, or without a valid body point).
    """
    dtype = intrinsics.dtype
    tail, tail_ok = triangulate_point(tail_px, tail_valid, intrinsics, extrinsics)
    tip, tip_ok = triangulate_point(tip_px, tip_valid, intrinsics, extrinsics)
    chord = tip - tail
    length = _safe_sqrt(jnp.sum(chord * chord))
    ok = tail_ok & tip_ok & (length > 1e-3 * radius_m) & jnp.any(body_valid)
    c = chord / jnp.where(ok, length, 1.0)
    c = jnp.where(ok, c, jnp.asarray([1.0, 0.0, 0.0], dtype))
    # An orthonormal pair (u, v) perpendicular to c, from the axis least aligned with it.
    axis = jnp.eye(3, dtype=dtype)[jnp.argmin(jnp.abs(c))]
    u = jnp.cross(c, axis)
    u = u / jnp.sqrt(jnp.sum(u * u))
    v = jnp.cross(c, u)
    mid = 0.5 * (tail + tip)
    half = 0.5 * arc_rad
    tail_m = mid - radius_m * jnp.sin(half) * c
    psi = jnp.arange(num_angles, dtype=dtype) * (2.0 * jnp.pi / num_angles)

    def pose_at(angle):
        z = jnp.cos(angle) * u + jnp.sin(angle) * v
        centre = mid + radius_m * jnp.cos(half) * jnp.cross(z, c)
        x = (tail_m - centre) / radius_m
        return jnp.stack([x, jnp.cross(z, x), z], axis=1), centre

    rots, ctrs = jax.vmap(pose_at)(psi)

    detections = (tail_px, tail_valid, tip_px, tip_valid, body_px, body_valid)
    score = jax.vmap(
        lambda rot, ctr: _rig_cost(
            rot, ctr, intrinsics, extrinsics, radius_m, arc_rad, detections, "sampson"
        )
    )(rots, ctrs)
    score = jnp.where(jnp.isfinite(score), score, jnp.inf)
    best = jnp.argmin(score)
    # The best other local minimum on the circular grid (else the best grid angle at
    # least a quarter turn away).
    prev, nxt = jnp.roll(score, 1), jnp.roll(score, -1)
    local_min = (score <= prev) & (score <= nxt)
    steps = jnp.abs(jnp.arange(num_angles) - best)
    far = jnp.minimum(steps, num_angles - steps) >= num_angles // 4
    others = jnp.where(local_min & (jnp.arange(num_angles) != best), score, jnp.inf)
    fallback = jnp.argmin(jnp.where(far, score, jnp.inf))
    second = jnp.where(jnp.isfinite(jnp.min(others)), jnp.argmin(others), fallback)
    pick = jnp.stack([best, second])
    rot_pick, ctr_pick, score_pick = rots[pick], ctrs[pick], score[pick]
    ok = ok & jnp.isfinite(score_pick)
    poses = jnp.concatenate([ctr_pick, jax.vmap(so3.log)(rot_pick)], axis=-1)
    poses = jnp.where(ok[:, None] & jnp.isfinite(poses), poses, 0.0)
    return poses, jnp.where(ok, score_pick, jnp.inf), ok


def best_pose_from_frame(
    intrinsics: Array,
    extrinsics: Array,
    radius_m: Array,
    arc_rad: Array,
    tail_px: Array,
    tail_valid: Array,
    tip_px: Array,
    tip_valid: Array,
    body_px: Array,
    body_valid: Array,
    fit: str = "direct",
    body_cost: str = "sampson",
) -> tuple[Array, Array]:
    """The lowest-score candidate of :func:`pose_candidates_from_frame`.

    Returns:
      pose: (6,) ``[b, axis-angle]`` (zeros when no candidate is ok).
      ok: () bool, True when at least one candidate is ok.
    """
    poses, score, ok = pose_candidates_from_frame(
        intrinsics,
        extrinsics,
        radius_m,
        arc_rad,
        tail_px,
        tail_valid,
        tip_px,
        tip_valid,
        body_px,
        body_valid,
        fit=fit,
        body_cost=body_cost,
    )
    best = jnp.argmin(score)
    return poses[best], ok[best]
