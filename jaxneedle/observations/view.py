"""What one particle's needle looks like in every camera (computed once per particle).

Every observation term reads from a ``NeedleView`` so the projection and the conic are
formed once per particle and frame, whatever the composition of terms.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxneedle.geometry import camera, conic
from jaxneedle.types import Scene


class NeedleView(NamedTuple):
    rotation_cam: Array  # (C, 3, 3) R_cam_needle
    center_cam: Array  # (C, 3) circle centre in each camera (m)
    conic_normalized: Array  # (C, 3, 3) circle conic in normalised image coordinates
    tail_px: Array  # (C, 2)
    tip_px: Array  # (C, 2)
    in_front: Array  # (C,) bool: centre, tail and tip in front of the camera


def needle_view(position: Array, rotation: Array, scene: Scene) -> NeedleView:
    """Project one pose (position (3,), rotation matrix (3, 3)) into every camera."""
    r = scene.radius_m
    tail_n = jnp.stack([r, jnp.zeros_like(r), jnp.zeros_like(r)])
    tip_n = jnp.stack([r * jnp.cos(scene.arc_rad), r * jnp.sin(scene.arc_rad), jnp.zeros_like(r)])

    def one_camera(intrinsics, extrinsics):
        rot_c = extrinsics[:3, :3] @ rotation
        ctr_c = extrinsics[:3, :3] @ position + extrinsics[:3, 3]
        pts = jnp.stack([ctr_c, rot_c @ tail_n + ctr_c, rot_c @ tip_n + ctr_c])
        px, front = camera.project(pts, intrinsics)
        con = conic.circle_conic_normalized(rot_c, ctr_c, r)
        return rot_c, ctr_c, con, px[1], px[2], jnp.all(front)

    return NeedleView(*jax.vmap(one_camera)(scene.intrinsics, scene.extrinsics))
