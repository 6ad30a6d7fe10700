"""Random draws for the filter's hot path: ``jax.random``'s streams, computed faster.

The filter draws ``6 N`` normals per frame for the motion noise (the regularisation
jitter is folded into it) and ``N`` uniforms for resampling.  On the CPU, JAX lowers the
threefry2x32 hash to a rolled ``while`` loop (to keep compile times down); the loop
cannot fuse with the transform that turns bits into normals, and it dominated a frame.
Here the same hash is written out round by round in ``jnp``, so XLA fuses hash,
uniform and inverse-CDF into one vectorised loop.

Streams: for threefry keys (the default) and JAX's default
``jax_threefry_partitionable=True``, ``random_bits`` and ``uniform`` return exactly
``jax.random.bits`` / ``jax.random.uniform`` (float32), and ``normal`` returns
``jax.random.normal`` to float32 round-off (same uniforms, a vectorisable ``erfinv``)
-- the same key gives the same numbers inside or outside ``vmap``.  With the flag
off, for other key implementations (``rbg``, ``unsafe_rbg``) and for other dtypes they
defer to ``jax.random`` itself.  Only the time changes, never the law.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x: Array, d: int) -> Array:
    return lax.shift_left(x, np.uint32(d)) | lax.shift_right_logical(x, np.uint32(32 - d))


def threefry2x32(key1: Array, key2: Array, x1: Array, x2: Array) -> tuple[Array, Array]:
    """The Threefry-2x32 block cipher (20 rounds), unrolled; uint32 in and out.

    Bit-identical to ``jax.extend.random.threefry2x32_p`` (tests check it); elementwise,
    so it fuses with its consumers.
    """
    ks = (key1, key2, key1 ^ key2 ^ _PARITY)
    x = [x1 + ks[0], x2 + ks[1]]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x[0] = x[0] + x[1]
            x[1] = _rotl(x[1], r)
            x[1] = x[0] ^ x[1]
        x[0] = x[0] + ks[(i + 1) % 3]
        x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x[0], x[1]


def _fast_path(key: Array, dtype) -> bool:
    return (
        jnp.dtype(dtype) == jnp.float32
        and jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
        and str(jax.random.key_impl(key)) == "threefry2x32"
        and bool(jax.config.jax_threefry_partitionable)
    )


def random_bits(key: Array, shape: tuple[int, ...]) -> Array:
    """uint32 bits of ``shape``: ``jax.random.bits(key, shape)`` (partitionable threefry:
    the flat index i is the counter pair (i >> 32, i & 0xffffffff), and the two output
    words are xor-ed).  ``key``: a threefry key."""
    _check_size(shape)
    return _bits_at(key, lax.iota(jnp.uint32, math.prod(shape)).reshape(shape))


def _check_size(shape: tuple[int, ...]) -> None:
    if math.prod(shape) >= 2**32:
        raise ValueError(f"shape: expected fewer than 2**32 elements, got {shape}")


def _bits_at(key: Array, counters: Array) -> Array:
    """The stream's uint32 words at flat indices ``counters`` (< 2**32)."""
    key_data = jax.random.key_data(key)
    y1, y2 = threefry2x32(key_data[0], key_data[1], jnp.zeros_like(counters), counters)
    return y1 ^ y2


def _unit_float(bits: Array) -> Array:
    """[0, 1) from the top 23 bits, as ``jax.random.uniform`` does."""
    return lax.bitcast_convert_type((bits >> 9) | np.uint32(0x3F800000), jnp.float32) - 1.0


def uniform(key: Array, shape: tuple[int, ...] = (), dtype=jnp.float32) -> Array:
    """``jax.random.uniform(key, shape, dtype)`` on [0, 1)."""
    if not _fast_path(key, dtype):
        return jax.random.uniform(key, shape, dtype)
    return _unit_float(random_bits(key, shape))


# Giles (2010), "Approximating the erfinv function": the single-precision coefficients
# that XLA's ErfInv uses too, central (w < 5) and tail branches.
_ERFINV_CENTRAL = (
    2.81022636e-08, 3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087,
    -0.00125372503, -0.00417768164, 0.246640727, 1.50140941,
)  # fmt: skip
_ERFINV_TAIL = (
    -0.000200214257, 0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773,
    -0.0076224613, 0.00943887047, 1.00167406, 2.83297682,
)  # fmt: skip


def erfinv(x: Array) -> Array:
    """float32 inverse error function on (-1, 1) (Giles' approximation).

    As ``lax.erf_inv`` but with ``w = -log((1 - x)(1 + x))`` instead of
    ``-log1p(-x^2)``: more accurate near +-1, and ``log`` stays vectorised when XLA
    fuses it with the hash (``log1p`` made the fused loop ~20x slower on the CPU).
    """
    w = -jnp.log((1.0 - x) * (1.0 + x))
    central = w < 5.0
    wc = w - 2.5
    wt = jnp.sqrt(jnp.maximum(w, 5.0)) - 3.0
    pc = jnp.full_like(x, _ERFINV_CENTRAL[0])
    pt = jnp.full_like(x, _ERFINV_TAIL[0])
    for c_central, c_tail in zip(_ERFINV_CENTRAL[1:], _ERFINV_TAIL[1:], strict=True):
        pc = c_central + pc * wc
        pt = c_tail + pt * wt
    return jnp.where(central, pc, pt) * x


def normal(key: Array, shape: tuple[int, ...] = (), dtype=jnp.float32) -> Array:
    """Standard normals, ``jax.random.normal(key, shape, dtype)``'s law and uniforms:
    ``sqrt(2) erfinv(u)``, u on (-1, 1) from the same bits; equal to it to float32
    round-off (``erfinv`` above instead of ``lax.erf_inv``)."""
    if not _fast_path(key, dtype):
        return jax.random.normal(key, shape, dtype)
    return _normal_from_bits(random_bits(key, shape))


def normal_columns(key: Array, shape: tuple[int, int], dtype=jnp.float32) -> Array:
    """``normal(key, shape).T`` for a 2-D ``shape`` (n, m), bit for bit: the m columns of
    the (n, m) draw as m contiguous rows of n.

    The same numbers in the layout a consumer of whole columns wants.  On the CPU,
    reading a column of an (n, m) array is a strided load, and a loop over particles
    that reads several columns does not vectorise: the motion step's quaternion update,
    which reads all six noise columns, ran several times slower that way
    (``benchmarks/README.md``).  Here each element hashes its own flat index
    ``i m + j`` of the (n, m) stream, so only the layout differs, not the law.
    """
    if len(shape) != 2:
        raise ValueError(f"shape: expected a 2-D shape (n, m), got {shape}")
    n, m = shape
    if not _fast_path(key, dtype):
        return jax.random.normal(key, shape, dtype).T
    _check_size(shape)
    counters = lax.broadcasted_iota(jnp.uint32, (m, n), 1) * np.uint32(m) + lax.broadcasted_iota(
        jnp.uint32, (m, n), 0
    )
    return _normal_from_bits(_bits_at(key, counters))


def _normal_from_bits(bits: Array) -> Array:
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    u = _unit_float(bits) * (np.float32(1.0) - lo) + lo
    return np.float32(np.sqrt(2.0)) * erfinv(jnp.maximum(lo, u))
