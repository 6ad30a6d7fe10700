"""The needle model: a circular arc of radius r from the tail (angle 0) to the tip.

Needle frame: circle in the x-y plane, centre at the origin, normal +z; tail at
``(r, 0, 0)``, tip at ``(r cos arc, r sin arc, 0)``, body counter-clockwise between.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

#: Common needle shapes, as arcs (rad).
ARC_3_8 = 3.0 * jnp.pi / 4.0
ARC_1_2 = jnp.pi


class Needle(NamedTuple):
    radius_m: Array  # () metres
    arc_rad: Array  # () radians, tail to tip


def needle_points(radius_m: Array, angles_rad: Array) -> Array:
    """(..., 3) needle-frame points at the given arc angles."""
    angles_rad = jnp.asarray(angles_rad)
    return jnp.stack(
        [
            radius_m * jnp.cos(angles_rad),
            radius_m * jnp.sin(angles_rad),
            jnp.zeros_like(angles_rad * radius_m),
        ],
        axis=-1,
    )


def tail_point(radius_m: Array) -> Array:
    return needle_points(radius_m, jnp.zeros(()))


def tip_point(radius_m: Array, arc_rad: Array) -> Array:
    return needle_points(radius_m, arc_rad)


def arc_angles(arc_rad: Array, num: int) -> Array:
    """``num`` evenly spaced angles from the tail (0) to the tip (``arc_rad``)."""
    return jnp.linspace(0.0, 1.0, num) * arc_rad
