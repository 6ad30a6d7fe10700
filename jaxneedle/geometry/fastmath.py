"""Vectorisable float32 sin / cos / arccos / arctan for the per-particle hot paths.

On the CPU, XLA lowers ``jnp.sin``, ``jnp.cos``, ``jnp.arccos`` and ``jnp.arctan2`` to
scalar library calls, 20-100x the cost of a vectorised multiply-add; a kernel evaluated
for every particle, body point and camera pays that on every call.  Here are Cephes'
float32 polynomials instead, elementwise multiply-adds, selects and at most one sqrt
(differentiable like any jnp expression):

* ``sin_cos``: ``sinf`` / ``cosf``, Cody-Waite reduction by pi / 2 and minimax
  polynomials on [-pi/4, pi/4], about 1 ulp for |x| < 8192;
* ``arccos``: ``acosf`` (via ``asinf``);
* ``atan_over``: ``atanf(t) / t``, the factor of a quaternion logarithm, and
  ``arctan2`` built on it;

``log1p`` (``x >= 0``), ``log(1 + x)`` without the float32 rounding of ``1 + x``;

and ``first_argmax``, ``jnp.argmax`` as two plain reductions (any dtype): XLA:CPU runs
argmax's variadic (value, index) reduction as a scalar loop; ``weighted_outer_sum``, a
weighted scatter matrix as k (k + 1) / 2 plain reductions (any dtype) instead of a dot.

Other dtypes use the ``jnp`` functions (``arccos``, ``sin_cos``).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array, lax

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


# Cephes asinf (float32): asin(x) = x + x z P(z), z = x^2, for |x| <= 0.5.
_ASIN_COEFFS = (4.2163199048e-2, 2.4181311049e-2, 4.5470025998e-2, 7.4953002686e-2, 1.6666752422e-1)
# Cephes atanf (float32): atan(x) = x + x z P(z), z = x^2, for |x| <= tan(pi / 8).
_ATAN_COEFFS = (8.05374449538e-2, -1.38776856032e-1, 1.99777106478e-1, -3.33329491539e-1)
_TAN_PI_8 = 0.41421356237309503


def _poly(z: Array, coeffs: tuple) -> Array:
    p = jnp.full_like(z, coeffs[0])
    for c in coeffs[1:]:
        p = p * z + c
    return p


def arccos(c: Array) -> Array:
    """``arccos`` of values in [-1, 1] (Cephes acosf) for float32; ``jnp.arccos`` for
    other dtypes."""
    if c.dtype != jnp.float32:
        return jnp.arccos(c)
    a = jnp.abs(c)
    big = a > 0.5
    x = jnp.where(big, jnp.sqrt(jnp.maximum(0.5 * (1.0 - a), 0.0)), a)
    z = x * x
    asin_x = x + x * z * _poly(z, _ASIN_COEFFS)
    acos_abs = jnp.where(big, 2.0 * asin_x, 0.5 * jnp.pi - asin_x)  # arccos(|c|)
    return jnp.where(c < 0.0, jnp.pi - acos_abs, acos_abs)


def log1p(x: Array) -> Array:
    """``log(1 + x)`` for ``x >= 0`` to a few ulps: ``log(u) * x / (u - 1)`` with
    ``u = 1 + x`` (the rounding of ``u`` cancels, in the value and in its derivative;
    ``x`` itself where ``u`` rounds to 1, ``inf`` at ``inf``).  Not ``jnp.log1p``, which
    does not stay vectorised in a fused per-particle loop on the CPU (``prng.erfinv``);
    and not ``log(1 + x)`` alone, which keeps no digit of an ``x`` below 6e-8 in float32
    (a Student t with 1e6 degrees of freedom scored every small residual 0)."""
    u = 1.0 + x
    d = u - 1.0
    exact = d == 0.0
    ratio = jnp.where(exact | jnp.isinf(x), 1.0, x / jnp.where(exact, 1.0, d))
    return jnp.where(exact, x, jnp.log(u) * ratio)


def atan_over(t: Array) -> Array:
    """``arctan(t) / t`` for float32 t in [0, 1] (1 at t = 0), Cephes atanf's reductions
    below tan(3 pi / 8); every caller reduces its argument to [0, 1] (beyond about 2.4,
    the third reduction it lacks, the error grows: 2e-3 at t = 10)."""
    mid = t > _TAN_PI_8
    x = jnp.where(mid, (t - 1.0) / (t + 1.0), t)
    z = x * x
    atan_x = x + x * z * _poly(z, _ATAN_COEFFS)
    ratio_small = 1.0 + z * _poly(z, _ATAN_COEFFS)  # atan(t) / t for t <= tan(pi / 8)
    t_safe = jnp.where(mid, t, 1.0)
    return jnp.where(mid, (0.25 * jnp.pi + atan_x) / t_safe, ratio_small)


def arctan2(y: Array, x: Array) -> Array:
    """``jnp.arctan2(y, x)`` from ``atan_over`` for float32 (0 at the origin; +pi, not
    -pi, for y = -0.0 and x < 0); ``jnp.arctan2`` for other dtypes."""
    if jnp.result_type(y, x) != jnp.float32:
        return jnp.arctan2(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax  # selects, not min / max: both coordinates keep their derivative at |y| = |x|
    num, den = jnp.where(swap, ax, ay), jnp.where(swap, ay, ax)
    t = jnp.where(den > 0.0, num / jnp.where(den > 0.0, den, 1.0), 0.0)
    a = t * atan_over(t)  # in [0, pi / 4]
    a = jnp.where(swap, 0.5 * jnp.pi - a, a)
    a = jnp.where(x < 0.0, jnp.pi - a, a)
    return jnp.where(y < 0.0, -a, a)


def first_argmax(v: Array) -> Array:
    """``jnp.argmax(v)`` (the index of the first maximum) of a 1-D array without NaN,
    as a vectorised max and min (about twice as fast on the CPU at N = 5000)."""
    index = lax.iota(jnp.int32, v.shape[0])
    return jnp.min(jnp.where(v == jnp.max(v), index, v.shape[0]))


def weighted_outer_sum(weights: Array, x: Array) -> Array:
    """``sum_n w_n x_n x_n^T`` ((k, k), symmetric) for (N,) weights and (N, k) rows.

    One plain reduction per entry of the lower triangle (21 for k = 6), not an einsum:
    under ``vmap`` over sequences the einsum is a batched dot of (k, N) by (N, k)
    matrices, slow on XLA:CPU for small N (B = 1024 sequences of N = 64: 12.6 against
    10.4 ms per frame for the whole filter step, with the Markley mean's 4 x 4); the
    reductions fuse with the products and are no slower for one sequence.
    """
    k = x.shape[-1]
    cols = [x[:, i] for i in range(k)]
    wc = [weights * c for c in cols]
    low = [[jnp.sum(wc[i] * cols[j]) for j in range(i + 1)] for i in range(k)]
    return jnp.stack([jnp.stack([low[max(i, j)][min(i, j)] for j in range(k)]) for i in range(k)])
