"""Normalised cross-correlation similarity (the paper's `NCCS` baseline, Ozguner et al.).

Each particle's needle is rendered as a sum of Gaussian splats along its projected arc,
``R(x) = sum_k g(x - s_k)`` with ``g(x) = exp(-|x|^2 / (2 w^2))``, and compared with the
frame's detection image D by normalised cross-correlation; the log-weight is
``nccs_gain * NCC`` summed over cameras.

Rendering every particle into a full image costs O(N H W) per frame.  For splats the
correlation has a closed form that needs no per-particle image:
``<D, R> = sum_k (D * g)(s_k)`` (the blurred detection image sampled at the splat
centres, computed once per frame), ``sum R = S 2 pi w^2`` and
``sum R^2 = pi w^2 sum_kl exp(-|s_k - s_l|^2 / (4 w^2))``.  ``render_splats`` renders
the same image explicitly (tests check the two agree; plots use it).

On the CPU the per-frame part (the blur as shifted sums, a ``corner_stack`` that gives a
bilinear sample's four pixels in one gather) is materialised once per frame, and the
per-particle part is written out over cameras, splats and splat pairs, so that under
``vmap`` it is elementwise over the particles (4-5x faster than array code).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array, lax

from jaxneedle.geometry import camera
from jaxneedle.needle import arc_angles, needle_points
from jaxneedle.observations.params import ObsParams
from jaxneedle.observations.view import NeedleView
from jaxneedle.types import Frame, Scene

NUM_SPLATS = 16
#: Half-width (px) of the detection image's blur kernel: it covers the splat profile to
#: 3 std for widths up to ``MAX_WIDTH_PX``.
BLUR_RADIUS_PX = 5
MAX_WIDTH_PX = BLUR_RADIUS_PX / 3.0


class NccFeatures(NamedTuple):
    blurred: Array  # (C, H, W) detection image convolved with the splat profile g
    corners: Array  # (C, H + 1, W + 1, 4) ``corner_stack`` of ``blurred``
    sum_d: Array  # (C,)
    sum_d2: Array  # (C,)
    num_pixels: Array  # ()


def _gaussian_kernel(width_px: Array, radius: int) -> Array:
    x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    return jnp.exp(-0.5 * x**2 / width_px**2)


def _separable_blur(image: Array, kernel: Array) -> Array:
    """(H, W) image convolved with ``kernel (x) kernel`` (odd length, symmetric; zero
    padding): ``lax.conv_general_dilated(..., "SAME")`` written as a sum of shifted
    copies, which XLA fuses into one loop per axis (the convolution was ~20x slower on
    the CPU for one-channel images)."""
    k = kernel.shape[0]
    r = (k - 1) // 2
    h, w = image.shape
    rows = jnp.pad(image, ((r, r), (0, 0)))
    # barrier: fused into the second pass, the first would be recomputed k times
    img = lax.optimization_barrier(sum(kernel[i] * rows[i : i + h, :] for i in range(k)))
    cols = jnp.pad(img, ((0, 0), (r, r)))
    return sum(kernel[i] * cols[:, i : i + w] for i in range(k))


def prepare_nccs(frame: Frame, params: ObsParams) -> NccFeatures:
    image = frame.image.astype(jnp.float32)
    kernel = _gaussian_kernel(params.nccs_width_px, BLUR_RADIUS_PX)
    # The barriers keep the blur and the corner stack loops of their own: fused into
    # their consumers, each would be recomputed for every read (4 corners, S splats).
    blurred = lax.optimization_barrier(jax.vmap(lambda im: _separable_blur(im, kernel))(image))
    corners = lax.optimization_barrier(jax.vmap(corner_stack)(blurred))
    h, w = image.shape[1], image.shape[2]
    return NccFeatures(
        blurred=blurred,
        corners=corners,
        sum_d=jnp.sum(image, axis=(1, 2)),
        sum_d2=jnp.sum(image * image, axis=(1, 2)),
        num_pixels=jnp.asarray(h * w, jnp.float32),
    )


def corner_stack(image: Array) -> Array:
    """(H + 1, W + 1, 4): at [y0 + 1, x0 + 1] the four pixels a bilinear sample reads
    for a point in the cell (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1), zero
    outside the image.  Built once per frame, it turns a sample's four gathers into
    one."""
    p = jnp.pad(image, 1)
    return jnp.stack([p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]], axis=-1)


def bilinear_from_corners(corners: Array, px: Array) -> Array:
    """Bilinear samples of an (H, W) image at (K, 2) pixel positions (x, y), zero
    outside, from ``corners = corner_stack(image)``: one gather per sample."""
    h1, w1 = corners.shape[0], corners.shape[1]
    x, y = px[:, 0], px[:, 1]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    i, j = x0 + 1.0, y0 + 1.0
    inside = (i >= 0) & (i <= w1 - 1) & (j >= 0) & (j <= h1 - 1)
    ic = jnp.clip(i, 0, w1 - 1).astype(jnp.int32)
    jc = jnp.clip(j, 0, h1 - 1).astype(jnp.int32)
    q = jnp.where(inside[:, None], corners[jc, ic], 0.0)
    return (
        q[:, 0] * (1 - fx) * (1 - fy)
        + q[:, 1] * fx * (1 - fy)
        + q[:, 2] * (1 - fx) * fy
        + q[:, 3] * fx * fy
    )


def splat_centers(view_rot: Array, view_ctr: Array, intrinsics: Array, scene: Scene) -> Array:
    pts = needle_points(scene.radius_m, arc_angles(scene.arc_rad, NUM_SPLATS))
    return camera.project(pts @ view_rot.T + view_ctr, intrinsics)[0]


def render_splats(centers_px: Array, height: int, width: int, width_px: Array) -> Array:
    """Explicit (H, W) rendering ``sum_k g(x - s_k)`` (for tests and plots)."""
    ys, xs = jnp.mgrid[0:height, 0:width]
    grid = jnp.stack([xs, ys], axis=-1).astype(jnp.float32)
    d2 = jnp.sum((grid[:, :, None, :] - centers_px[None, None]) ** 2, axis=-1)
    return jnp.sum(jnp.exp(-0.5 * d2 / width_px**2), axis=-1)


def _pair_overlap_sum(centers_px: Array, inv_4w2: Array) -> Array:
    """``sum_kl exp(-|s_k - s_l|^2 / (4 w^2))`` over all ordered pairs of the (S, 2)
    centres: S for k = l plus twice the S (S - 1) / 2 pairs k < l, written out term by
    term.  Under ``vmap`` the terms are one elementwise loop over the particles; the
    (S, S) array summed over its small axes became a reduction ~20x slower on the CPU."""
    s = centers_px.shape[0]
    x = [centers_px[k, 0] for k in range(s)]
    y = [centers_px[k, 1] for k in range(s)]
    off = jnp.zeros((), centers_px.dtype)
    for k in range(s):
        for m in range(k + 1, s):
            dx, dy = x[k] - x[m], y[k] - y[m]
            off = off + jnp.exp(-(dx * dx + dy * dy) * inv_4w2)
    return s + 2.0 * off


def ncc_closed_form(
    centers_px: Array, corners: Array, sum_d: Array, sum_d2: Array, num_pixels: Array, w: Array
) -> Array:
    """NCC between D and the splat rendering, without rendering (``corners``: the
    ``corner_stack`` of the blurred D).  Sums over the S splats are written out: under
    ``vmap`` a reduction over a small axis is a slow loop on the CPU."""
    s = centers_px.shape[0]
    samples = bilinear_from_corners(corners, centers_px)
    dot = sum(samples[k] for k in range(s))
    sum_r = s * 2.0 * jnp.pi * w**2
    sum_r2 = jnp.pi * w**2 * _pair_overlap_sum(centers_px, 1.0 / (4.0 * w**2))
    cov = dot - sum_d * sum_r / num_pixels
    var_d = jnp.maximum(sum_d2 - sum_d**2 / num_pixels, 1e-6)
    var_r = jnp.maximum(sum_r2 - sum_r**2 / num_pixels, 1e-6)
    return cov / jnp.sqrt(var_d * var_r)


def nccs_log_likelihood(
    view: NeedleView, feats: NccFeatures, scene: Scene, params: ObsParams
) -> Array:
    # Cameras in a Python loop, not vmap: under the particles' vmap each camera's terms
    # are then loops over the particles alone, vectorised (with the camera axis
    # innermost they ran two lanes wide).
    total = jnp.zeros((), feats.sum_d.dtype)
    for c in range(feats.sum_d.shape[0]):
        centers = splat_centers(
            view.rotation_cam[c], view.center_cam[c], scene.intrinsics[c], scene
        )
        ncc = ncc_closed_form(
            centers,
            feats.corners[c],
            feats.sum_d[c],
            feats.sum_d2[c],
            feats.num_pixels,
            params.nccs_width_px,
        )
        total = total + jnp.where(feats.sum_d2[c] > 0.0, ncc, 0.0)
    return params.nccs_gain * total
