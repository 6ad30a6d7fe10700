"""The compiler options of jaxneedle's programs (``jaxneedle.xla_options``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxneedle import prng, xla_options


@pytest.fixture
def fresh_options(monkeypatch):
    """``compiler_options`` re-read under the test's environment, and again after."""
    xla_options.compiler_options.cache_clear()
    yield monkeypatch
    xla_options.compiler_options.cache_clear()


def test_512_bit_vectors_only_on_avx512_hosts_and_xla_flags_win(fresh_options):
    fresh_options.setenv("XLA_FLAGS", "--xla_cpu_parallel_codegen_split_count=1")
    fresh_options.setattr(xla_options, "_cpu_flags", lambda: {"sse2", "avx2", "avx512f"})
    assert xla_options.compiler_options() == {"xla_cpu_prefer_vector_width": 512}
    xla_options.compiler_options.cache_clear()
    fresh_options.setattr(xla_options, "_cpu_flags", lambda: {"sse2", "avx2"})
    assert xla_options.compiler_options() is None
    xla_options.compiler_options.cache_clear()
    fresh_options.setattr(xla_options, "_cpu_flags", lambda: {"avx512f"})
    fresh_options.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=256")
    assert xla_options.compiler_options() is None  # the user's width wins


def test_cpu_flags_of_this_host_are_read():
    flags = xla_options._cpu_flags()
    assert isinstance(flags, set)
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            has_flags_line = any(line.startswith("flags") for line in f)
    except OSError:
        has_flags_line = False
    assert bool(flags) == has_flags_line


def test_wide_vectors_give_the_same_normals_bit_for_bit():
    """512 bits wide (forced here, whatever the host) the elementwise hash and normal
    transform give exactly the numbers of XLA's default build (and jax.random's to
    float32 round-off)."""
    key = jax.random.key(7)

    def draw(k):
        return prng.normal_columns(k, (4099, 6))

    wide = jax.jit(draw, compiler_options={"xla_cpu_prefer_vector_width": 512})(key)
    default = jax.jit(draw)(key)
    np.testing.assert_array_equal(np.asarray(wide), np.asarray(default))
    reference = np.asarray(jax.random.normal(key, (4099, 6), jnp.float32)).T
    np.testing.assert_allclose(np.asarray(wide), reference, rtol=1e-5, atol=1e-6)


def test_jit_passes_the_options_and_keyword_arguments(monkeypatch):
    seen = {}

    def fake_jit(fun, **kwargs):
        seen.update(kwargs)
        return fun

    monkeypatch.setattr(xla_options.jax, "jit", fake_jit)
    monkeypatch.setattr(xla_options, "compiler_options", lambda: {"x": 1})
    assert xla_options.jit(abs, static_argnames=("config",)) is abs
    assert seen == {"compiler_options": {"x": 1}, "static_argnames": ("config",)}
