"""The compiled-filter cache (``jaxneedle.xla_cache``): folder choice, JAX's settings, and
that compiled programs land in the folder (in fresh interpreters: JAX reads its cache
settings once, and the test session has its own cache configured)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import pytest

from jaxneedle import xla_cache

ROOT = Path(__file__).resolve().parents[1]


def test_default_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv(xla_cache.ENV_DIR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert xla_cache.default_dir() == tmp_path / "xdg" / "jaxneedle" / "xla"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert xla_cache.default_dir() == tmp_path / "home" / ".cache" / "jaxneedle" / "xla"
    monkeypatch.setenv(xla_cache.ENV_DIR, str(tmp_path / "mine"))
    assert xla_cache.default_dir() == tmp_path / "mine"


def test_a_configured_cache_is_kept(tmp_path):
    """The test session configured JAX's cache (conftest): ``enable`` leaves it alone."""
    before = jax.config.jax_compilation_cache_dir
    assert before
    assert xla_cache.enable(tmp_path / "other") == Path(before)
    assert jax.config.jax_compilation_cache_dir == before
    assert not (tmp_path / "other").exists()


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "1"])
def test_bad_max_bytes(bad):
    with pytest.raises(ValueError, match="max_bytes: expected a positive integer"):
        xla_cache.enable(max_bytes=bad)


_SCRIPT = textwrap.dedent(
    """
    import json, sys
    mode, folder = sys.argv[1], sys.argv[2]
    if mode == "no-filelock":
        sys.modules["filelock"] = None  # an import of it raises ImportError
    import jax, jax.numpy as jnp
    from jaxneedle import xla_cache

    used = xla_cache.enable(folder, max_bytes=2**26)
    jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)(jnp.arange(3.0)).block_until_ready()
    print(json.dumps({
        "used": None if used is None else str(used),
        "dir": jax.config.jax_compilation_cache_dir,
        "max_size": jax.config.jax_compilation_cache_max_size,
    }))
    """
)


def _run(mode: str, folder: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, mode, str(folder)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_enable_stores_compiled_programs_in_the_folder(tmp_path):
    folder = tmp_path / "nested" / "cache"
    got = _run("plain", folder)
    assert got == {"used": str(folder), "dir": str(folder), "max_size": 2**26}
    entries = [p for p in folder.iterdir() if not p.name.startswith(".")]
    assert entries, "no compiled program was written"
    # A second process finds the same entries (and adds none for the same program).
    names = sorted(p.name for p in entries)
    _run("plain", folder)
    assert sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) == names


def test_without_filelock_the_cache_stays_off(tmp_path):
    """No lock, no cache: JAX's unlocked writes could be read half-written."""
    got = _run("no-filelock", tmp_path / "cache")
    assert got["used"] is None and not got["dir"]
    assert not (tmp_path / "cache").exists()
