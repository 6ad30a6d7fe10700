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
    cams = []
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
        k = scene.intrinsics[c]
        tail_px, tail_front = camera.project_components(tail_c, k)
        tip_px, tip_front = camera.project_components(tip_c, k)
        in_front = (ctr_c[2] > camera.MIN_DEPTH_M) & tail_front & tip_front
        con = conic.circle_conic_entries(
            [rot_c[i][0] for i in range(3)],
            [rot_c[i][1] for i in range(3)],
            [rot_c[i][2] for i in range(3)],
            ctr_c,
            r,
        )
        cams.append((rot_c, ctr_c, con, tail_px, tip_px, in_front))
    view = _NeedleViewWithEntries(
        rotation_cam=jnp.stack([jnp.stack([jnp.stack(row) for row in cam[0]]) for cam in cams]),
        center_cam=jnp.stack([jnp.stack(cam[1]) for cam in cams]),
        conic_normalized=jnp.stack([conic.conic_from_entries(cam[2]) for cam in cams]),
        tail_px=jnp.stack([jnp.stack(cam[3]) for cam in cams]),
        tip_px=jnp.stack([jnp.stack(cam[4]) for cam in cams]),
        in_front=jnp.stack([cam[5] for cam in cams]),
    )
    view.conic_entries = tuple(cam[2] for cam in cams)
    return view


class _NeedleViewWithEntries(NeedleView):
    """A ``NeedleView`` that also keeps the conic entries as separate scalars.

    A private fast path: terms that read ``conic_entries(view, c)`` instead of indexing
    ``conic_normalized`` stay elementwise under ``vmap``, whereas XLA (CPU) recomputes
    the whole conic inside every entry of the stacked (N, C, 3, 3) array.  Anything
    that rebuilds the tuple (pytree round trips, ``_replace``) gets a plain
    ``NeedleView`` back and the arrays are used; the values are the same.
    """


def conic_entries(view: NeedleView, camera_index: int) -> dict:
    """``{(i, j): C_ij, i <= j}`` of ``view.conic_normalized[camera_index]``."""
    entries = getattr(view, "conic_entries", None)
    if entries is not None:
        return entries[camera_index]
    con = view.conic_normalized[camera_index]
    return {(i, j): con[i, j] for i in range(3) for j in range(i, 3)}
