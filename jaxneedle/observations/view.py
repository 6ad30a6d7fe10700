"""What one particle's needle looks like in every camera (computed once per particle).

Every observation term reads from a ``NeedleView`` so the projection and the conic are
formed once per particle and frame, whatever the composition of terms.
"""

from __future__ import annotations

from typing import NamedTuple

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
    """Project one pose (position (3,), rotation matrix (3, 3)) into every camera.

    Written scalar by scalar, with a Python loop over the (static) cameras: under
    ``vmap`` over particles every quantity is then one (N,) array and XLA fuses the whole
    view (and the terms reading it) into a few loops; batched tiny matrix products and
    slices of (N, C, 3, 3) intermediates are several times slower on the CPU.
    """
    r = scene.radius_m
    tip_x, tip_y = r * jnp.cos(scene.arc_rad), r * jnp.sin(scene.arc_rad)
    p = [position[i] for i in range(3)]
    rot = [[rotation[i, j] for j in range(3)] for i in range(3)]
    num_cameras = scene.intrinsics.shape[0]
    out = {name: [] for name in NeedleView._fields}
    for c in range(num_cameras):
        ext = scene.extrinsics[c]
        e = [[ext[i, j] for j in range(4)] for i in range(3)]
        rot_c = [
            [e[i][0] * rot[0][j] + e[i][1] * rot[1][j] + e[i][2] * rot[2][j] for j in range(3)]
            for i in range(3)
        ]
        ctr_c = [e[i][0] * p[0] + e[i][1] * p[1] + e[i][2] * p[2] + e[i][3] for i in range(3)]
        # Tail (r, 0, 0) and tip (r cos arc, r sin arc, 0) in the needle frame.
        tail_c = [r * rot_c[i][0] + ctr_c[i] for i in range(3)]
        tip_c = [tip_x * rot_c[i][0] + tip_y * rot_c[i][1] + ctr_c[i] for i in range(3)]
        rot_arr = jnp.stack([jnp.stack(row) for row in rot_c])
        ctr_arr = jnp.stack(ctr_c)
        px, front = camera.project(
            jnp.stack([ctr_arr, jnp.stack(tail_c), jnp.stack(tip_c)]), scene.intrinsics[c]
        )
        out["rotation_cam"].append(rot_arr)
        out["center_cam"].append(ctr_arr)
        out["conic_normalized"].append(conic.circle_conic_normalized(rot_arr, ctr_arr, r))
        out["tail_px"].append(px[1])
        out["tip_px"].append(px[2])
        out["in_front"].append(front[0] & front[1] & front[2])
    return NeedleView(*(jnp.stack(out[name]) for name in NeedleView._fields))
