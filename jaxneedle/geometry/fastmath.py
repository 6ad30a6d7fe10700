"""Vectorisable float32 sin / cos for the per-particle hot paths.

On the CPU, XLA lowers ``jnp.sin`` / ``jnp.cos`` to scalar library calls, about 20x the
cost of a vectorised multiply-add; a kernel evaluated for every particle, body point
and camera pays that on every call.  ``sin_cos`` is Cephes' ``sinf`` / ``cosf``:
Cody-Waite reduction by pi / 2 and minimax polynomials on [-pi/4, pi/4], about 1 ulp in
float32 for |x| < 8192, elementwise multiply-adds and selects only (differentiable
like any jnp expression).  Other dtypes use ``jnp.sin`` / ``jnp.cos``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

_TWO_OVER_PI = 0.6366197723675814
_PIO2_HI, _PIO2_MID, _PIO2_LO = 1.5703125, 4.837512969970703125e-4, 7.549789954891882e-8
#: sin(r) = r + r z P(z), z = r^2, |r| <= pi / 4.
SIN_COEFFS = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
#: cos(r) = 1 - z / 2 + z^2 Q(z).
COS_COEFFS = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def sin_cos_reduced(x: Array) -> tuple[Array, Array, Array]:
    """(sin x, cos x, q) for float32 ``x``, where q = round(2 x / pi) is the reduction's
    quadrant count (q = 0: |x| <= pi / 4, the polynomials' own range)."""
    q = jnp.round(x * _TWO_OVER_PI)
    r = ((x - q * _PIO2_HI) - q * _PIO2_MID) - q * _PIO2_LO
    z = r * r
    s1, s2, s3 = SIN_COEFFS
    c1, c2, c3 = COS_COEFFS
    sin_r = r + r * z * (s1 + z * (s2 + z * s3))
    cos_r = 1.0 - 0.5 * z + z * z * (c1 + z * (c2 + z * c3))
    quad = q.astype(jnp.int32) & 3
    sin_x = jnp.where(
        quad == 0, sin_r, jnp.where(quad == 1, cos_r, jnp.where(quad == 2, -sin_r, -cos_r))
    )
    cos_x = jnp.where(
        quad == 0, cos_r, jnp.where(quad == 1, -sin_r, jnp.where(quad == 2, -cos_r, sin_r))
    )
    return sin_x, cos_x, q


def sin_cos(x: Array) -> tuple[Array, Array]:
    """(sin x, cos x): the polynomial form for float32, ``jnp.sin`` / ``jnp.cos`` else."""
    x = jnp.asarray(x)
    if x.dtype == jnp.float32:
        s, c, _ = sin_cos_reduced(x)
        return s, c
    return jnp.sin(x), jnp.cos(x)
