"""Normalised cross-correlation similarity (the paper's `NCCS` baseline, Ozguner et al.).

Each particle's needle is rendered as a sum of Gaussian splats along its projected arc,
``R(x) = sum_k g(x - s_k)`` with ``g(x) = exp(-|x|^2 / (2 w^2))``, and compared with the
frame's detection image D by normalised cross-correlation; the log-weight is
``nccs_gain * NCC`` summed over cameras.

Rendering every particle into a full image costs O(N H W) per frame.  For splats the
correlation has a closed form that needs no per-particle image, for the rendering
inside the image as a renderer draws it (splats behind the camera not drawn; 1 is the
image's indicator, ``*`` a convolution):

- ``<D, R> = sum_k (D * g)(s_k)``, the blurred detection image at the splat centres;
- ``sum R = sum_k (1 * g)(s_k)``, each splat's mass on the image's pixels;
- ``sum R^2 = sum_k (1 * g^2)(s_k) + sum_{k != l} exp(-|s_k - s_l|^2 / (4 w^2)) b_kl``:
  ``g(x - s_k) g(x - s_l)`` is ``exp(-|s_k - s_l|^2 / (4 w^2)) g^2(x - m_kl)`` about
  the midpoint m_kl, so ``b_kl = (1 * g^2)(m_kl)`` exactly; it is taken as the mean of
  ``(1 * g^2)`` at s_k and s_l (the same well inside the image, and close for a pair
  that straddles an edge, whose term is small).

The three images ``D * g``, ``1 * g`` and ``1 * g^2`` are computed once per frame, with a
margin of ``BLUR_RADIUS_PX`` beyond the image (a splat just outside still reads what
its tail covers), and sampled bilinearly, all three in one gather (on the CPU a second
gather per splat cost more than the rest of the term).  The image is a rectangle and g
separable, so the two mass images are outer products of 1-D profiles.  Well inside
the image the masses are the constants ``2 pi w^2`` and ``pi w^2`` of the unclipped
rendering.  ``render_splats`` renders the
same image explicitly (tests check the two agree; plots use it).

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
    # (C, H + 2 P, W + 2 P) detection image convolved with the splat profile g, on the
    # image and a margin of P = BLUR_RADIUS_PX pixels around it (zero-padded D)
    blurred: Array
    # (C, H + 2 P + 1, W + 2 P + 1, 12) ``corner_stack`` of [D * g, 1 * g, 1 * g^2]
    corners: Array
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


def _mass_profile(length: int, kernel: Array) -> Array:
    """(length + 2 P,) ``sum_i kernel[i] [x + i - P on the axis]``: the 1-D profile of a
    splat's mass on an axis of ``length`` pixels, at positions -P .. length - 1 + P."""
    r = BLUR_RADIUS_PX
    inside = jnp.pad(jnp.ones(length, kernel.dtype), 2 * r)
    n = length + 2 * r
    return sum(kernel[i] * inside[i : i + n] for i in range(kernel.shape[0]))


def _mass_corners(height: int, width: int, kernel: Array) -> Array:
    """(H + 2 P + 1, W + 2 P + 1, 8): the ``corner_stack`` of the two mass images
    ``1 * g`` and ``1 * g^2`` (P = ``BLUR_RADIUS_PX``), each the outer product of its
    row and column profiles, written as broadcast products (one elementwise loop; the
    outer products and stacks took as long as the detection image's blur)."""
    out = []
    for k in (kernel, kernel * kernel):
        gy, gx = jnp.pad(_mass_profile(height, k), 1), jnp.pad(_mass_profile(width, k), 1)
        y0, y1 = gy[:-1, None], gy[1:, None]
        x0, x1 = gx[None, :-1], gx[None, 1:]
        out += [y0 * x0, y0 * x1, y1 * x0, y1 * x1]
    return jnp.stack(out, axis=-1)


def prepare_nccs(frame: Frame, params: ObsParams) -> NccFeatures:
    image = frame.image.astype(jnp.float32)
    kernel = _gaussian_kernel(params.nccs_width_px, BLUR_RADIUS_PX)
    r = BLUR_RADIUS_PX
    padded = jnp.pad(image, ((0, 0), (r, r), (r, r)))
    h, w = image.shape[1], image.shape[2]
    # The barriers keep the blur and the corner stack loops of their own: fused into
    # their consumers, each would be recomputed for every read (4 corners, S splats).
    blurred = lax.optimization_barrier(jax.vmap(lambda im: _separable_blur(im, kernel))(padded))
    masses = _mass_corners(h, w, kernel)
    corners = lax.optimization_barrier(
        jax.vmap(lambda b: jnp.concatenate([corner_stack(b), masses], axis=-1))(blurred)
    )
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
    """Bilinear samples at (K, 2) pixel positions (x, y), zero outside the image, from
    ``corners``: the ``corner_stack`` of one (H, W) image, or of n images concatenated
    on the last axis ((H + 1, W + 1, 4 n)).  One gather per sample for all n images.

    Returns:
      (K, n) samples.
    """
    h1, w1 = corners.shape[0], corners.shape[1]
    n = corners.shape[2] // 4
    x, y = px[:, 0], px[:, 1]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    i, j = x0 + 1.0, y0 + 1.0
    inside = (i >= 0) & (i <= w1 - 1) & (j >= 0) & (j <= h1 - 1)
    ic = jnp.clip(i, 0, w1 - 1).astype(jnp.int32)
    jc = jnp.clip(j, 0, h1 - 1).astype(jnp.int32)
    q = jnp.where(inside[:, None], corners[jc, ic], 0.0)
    return jnp.stack(
        [
            q[:, 4 * c] * (1 - fx) * (1 - fy)
            + q[:, 4 * c + 1] * fx * (1 - fy)
            + q[:, 4 * c + 2] * (1 - fx) * fy
            + q[:, 4 * c + 3] * fx * fy
            for c in range(n)
        ],
        axis=-1,
    )


def splat_centers(
    view_rot: Array, view_ctr: Array, intrinsics: Array, scene: Scene
) -> tuple[Array, Array]:
    """(S, 2) splat centres (px) along the needle's arc in one camera, and (S,) whether
    each lies in front of the camera."""
    pts = needle_points(scene.radius_m, arc_angles(scene.arc_rad, NUM_SPLATS))
    return camera.project(pts @ view_rot.T + view_ctr, intrinsics)


def render_splats(centers_px: Array, height: int, width: int, width_px: Array) -> Array:
    """Explicit (H, W) rendering ``sum_k g(x - s_k)`` (for tests and plots)."""
    ys, xs = jnp.mgrid[0:height, 0:width]
    grid = jnp.stack([xs, ys], axis=-1).astype(jnp.float32)
    d2 = jnp.sum((grid[:, :, None, :] - centers_px[None, None]) ** 2, axis=-1)
    return jnp.sum(jnp.exp(-0.5 * d2 / width_px**2), axis=-1)


def _pair_overlap_sum(x: list, y: list, inv_4w2: Array, sq_mass: list) -> Array:
    """``sum R^2`` of the splats centred at ``(x[k], y[k])``: ``sum_k sq_mass[k]`` plus
    twice ``sum_{k < l} exp(-|s_k - s_l|^2 / (4 w^2)) (sq_mass[k] + sq_mass[l]) / 2``,
    written out term by term.  Under ``vmap`` the terms are one elementwise loop over the
    particles; the (S, S) array summed over its small axes became a reduction ~20x
    slower on the CPU."""
    s = len(x)
    off = jnp.zeros((), x[0].dtype)
    for k in range(s):
        for m in range(k + 1, s):
            dx, dy = x[k] - x[m], y[k] - y[m]
            off = off + jnp.exp(-(dx * dx + dy * dy) * inv_4w2) * (sq_mass[k] + sq_mass[m])
    return sum(sq_mass) + off


def ncc_closed_form(
    centers_px: Array, in_front: Array, feats: NccFeatures, camera_index: int, w: Array
) -> Array:
    """NCC between camera ``camera_index``'s D and the splat rendering inside the
    image, without rendering.

    Args:
      centers_px: (S, 2) splat centres (x, y) in pixels; in_front: (S,) bool (a splat
        behind the camera is not drawn).
      feats: the frame's ``prepare_nccs``.  w: the splat width (px).

    Sums over the S splats are written out: under ``vmap`` a reduction over a small
    axis is a slow loop on the CPU.
    """
    s = centers_px.shape[0]
    c = camera_index
    r = BLUR_RADIUS_PX
    samples = bilinear_from_corners(feats.corners[c], centers_px + r)  # (S, 3)
    # A splat behind the camera: its samples dropped, and moved far away for the pair
    # terms.  Per splat on scalars: a select on the (S, 2) array split the fused loop
    # into one kernel per splat (1.5x slower for the whole term).
    far = jnp.asarray(-1e4, centers_px.dtype)
    front = [in_front[k] for k in range(s)]
    x = [jnp.where(front[k], centers_px[k, 0], far) for k in range(s)]
    y = [jnp.where(front[k], centers_px[k, 1], far) for k in range(s)]
    dot = sum(jnp.where(front[k], samples[k, 0], 0.0) for k in range(s))
    sum_r = sum(jnp.where(front[k], samples[k, 1], 0.0) for k in range(s))
    sq_mass = [jnp.where(front[k], samples[k, 2], 0.0) for k in range(s)]
    sum_r2 = _pair_overlap_sum(x, y, 1.0 / (4.0 * w**2), sq_mass)
    sum_d, num_pixels = feats.sum_d[c], feats.num_pixels
    cov = dot - sum_d * sum_r / num_pixels
    var_d = jnp.maximum(feats.sum_d2[c] - sum_d**2 / num_pixels, 1e-6)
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
        centers, in_front = splat_centers(
            view.rotation_cam[c], view.center_cam[c], scene.intrinsics[c], scene
        )
        ncc = ncc_closed_form(centers, in_front, feats, c, params.nccs_width_px)
        total = total + jnp.where(feats.sum_d2[c] > 0.0, ncc, 0.0)
    return params.nccs_gain * total
