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


class NccFeatures(NamedTuple):
    blurred: Array  # (C, H, W) detection image convolved with the splat profile g
    sum_d: Array  # (C,)
    sum_d2: Array  # (C,)
    num_pixels: Array  # ()


def _gaussian_kernel(width_px: Array, radius: int) -> Array:
    x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    return jnp.exp(-0.5 * x**2 / width_px**2)


def _separable_blur(image: Array, kernel: Array) -> Array:
    """(H, W) image convolved with ``kernel (x) kernel`` (zero padding)."""
    k = kernel.shape[0]
    img = image[None, None]
    img = lax.conv_general_dilated(img, kernel.reshape(1, 1, k, 1), (1, 1), "SAME")
    img = lax.conv_general_dilated(img, kernel.reshape(1, 1, 1, k), (1, 1), "SAME")
    return img[0, 0]


def prepare_nccs(frame: Frame, params: ObsParams) -> NccFeatures:
    image = frame.image.astype(jnp.float32)
    kernel = _gaussian_kernel(params.nccs_width_px, 5)
    blurred = jax.vmap(lambda im: _separable_blur(im, kernel))(image)
    h, w = image.shape[1], image.shape[2]
    return NccFeatures(
        blurred=blurred,
        sum_d=jnp.sum(image, axis=(1, 2)),
        sum_d2=jnp.sum(image * image, axis=(1, 2)),
        num_pixels=jnp.asarray(h * w, jnp.float32),
    )


def bilinear(image: Array, px: Array) -> Array:
    """Sample an (H, W) image at (K, 2) pixel positions (x, y); zero outside."""
    h, w = image.shape
    x, y = px[:, 0], px[:, 1]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0

    def at(xi, yi):
        inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
        xc = jnp.clip(xi, 0, w - 1).astype(jnp.int32)
        yc = jnp.clip(yi, 0, h - 1).astype(jnp.int32)
        return jnp.where(inside, image[yc, xc], 0.0)

    return (
        at(x0, y0) * (1 - fx) * (1 - fy)
        + at(x0 + 1, y0) * fx * (1 - fy)
        + at(x0, y0 + 1) * (1 - fx) * fy
        + at(x0 + 1, y0 + 1) * fx * fy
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


def ncc_closed_form(
    centers_px: Array, blurred: Array, sum_d: Array, sum_d2: Array, num_pixels: Array, w: Array
) -> Array:
    """NCC between D and the splat rendering, without rendering."""
    s = centers_px.shape[0]
    dot = jnp.sum(bilinear(blurred, centers_px))
    sum_r = s * 2.0 * jnp.pi * w**2
    diff = centers_px[:, None, :] - centers_px[None, :, :]
    sum_r2 = jnp.pi * w**2 * jnp.sum(jnp.exp(-jnp.sum(diff**2, axis=-1) / (4.0 * w**2)))
    cov = dot - sum_d * sum_r / num_pixels
    var_d = jnp.maximum(sum_d2 - sum_d**2 / num_pixels, 1e-6)
    var_r = jnp.maximum(sum_r2 - sum_r**2 / num_pixels, 1e-6)
    return cov / jnp.sqrt(var_d * var_r)


def nccs_log_likelihood(
    view: NeedleView, feats: NccFeatures, scene: Scene, params: ObsParams
) -> Array:
    def one_camera(rot, ctr, k, blurred, sd, sd2):
        centers = splat_centers(rot, ctr, k, scene)
        return ncc_closed_form(centers, blurred, sd, sd2, feats.num_pixels, params.nccs_width_px)

    ncc = jax.vmap(one_camera)(
        view.rotation_cam,
        view.center_cam,
        scene.intrinsics,
        feats.blurred,
        feats.sum_d,
        feats.sum_d2,
    )
    has_image = feats.sum_d2 > 0.0
    return params.nccs_gain * jnp.sum(jnp.where(has_image, ncc, 0.0))
