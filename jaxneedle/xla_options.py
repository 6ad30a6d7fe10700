"""Compiler options of jaxneedle's compiled programs: XLA:CPU's vector width.

XLA:CPU compiles through LLVM, which vectorises loops 256 bits wide by default, also on
CPUs with AVX-512 (512-bit code lowers the clock of some older Intel server chips).  The
filter's hot loops are elementwise integer and float arithmetic over particles (the
threefry hash of the motion noise, the circle projection and likelihoods), so on an
AVX-512 CPU they run nearly twice as many particles per instruction 512 bits wide: on
this repository's 2-core AMD EPYC VM the motion noise of 65 536 particles (6 normals
each) takes 0.65 ms instead of 1.17, bit for bit the same numbers, and a ``2pt+em``
frame of 5000 particles is about a tenth faster (``benchmarks/README.md``).

Only the machine code changes, not the program: elementwise results are the same bits.
Reductions (sums over particles) may be associated differently, so figures can differ
by float32 round-off, and a resampling draw that falls within round-off of a stratum
boundary can pick the neighbouring particle.

``compiler_options()`` asks for 512-bit vectors when the host CPU has AVX-512
(``avx512f`` in ``/proc/cpuinfo``; elsewhere LLVM could not use them anyway) and the
user has not chosen a width: an ``--xla_cpu_prefer_vector_width=...`` in ``XLA_FLAGS``
wins (``=256`` restores XLA's default).  The option is XLA:CPU's; other backends ignore
it.  Every filter program jaxneedle compiles uses ``jit`` below.
"""

from __future__ import annotations

import functools
import os

import jax

#: The XLA debug option that sets LLVM's preferred vector width (bits) on the CPU.
VECTOR_WIDTH_OPTION = "xla_cpu_prefer_vector_width"


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.partition(":")[2].split())
    except OSError:
        pass
    return set()


@functools.cache
def compiler_options() -> dict | None:
    """``{"xla_cpu_prefer_vector_width": 512}`` on an AVX-512 host unless ``XLA_FLAGS``
    names a width; else None (XLA's defaults).  Read once per process."""
    if VECTOR_WIDTH_OPTION in os.environ.get("XLA_FLAGS", ""):
        return None
    if "avx512f" not in _cpu_flags():
        return None
    return {VECTOR_WIDTH_OPTION: 512}


def jit(fun, **kwargs):
    """``jax.jit(fun, **kwargs)`` with ``compiler_options()``."""
    return jax.jit(fun, compiler_options=compiler_options(), **kwargs)
