"""The notebooks run top to bottom (executed with nbclient, as a user would)."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

from jaxneedle import xla_cache

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    env_cwd = tmp_path  # outputs land in a temp dir, never in the repo
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(env_cwd)}}
    )
    # The kernel's environment (this worker's own is left as it is).
    env = dict(os.environ)
    env.setdefault("MPLBACKEND", "Agg")
    # The kernel must import this checkout's jaxneedle even when it is not installed.
    repo = str(Path(__file__).resolve().parents[1])
    paths = [repo] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    # A notebook that turns on the compiled-program cache (``xla_cache.enable()``) shares
    # the suite's (tests/conftest.py), which the kernel reads from JAX's environment
    # variables (``enable`` keeps a folder JAX already has, and its size limit); with the
    # suite's cache off it gets a fresh folder of its own, never the home folder's.
    cache_dir = jax.config.jax_compilation_cache_dir
    if cache_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
        env["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(jax.config.jax_compilation_cache_max_size)
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(
            jax.config.jax_persistent_cache_min_compile_time_secs
        )
    else:
        env[xla_cache.ENV_DIR] = str(tmp_path / "xla-cache")
    client.execute(env=env)
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors


def test_there_are_notebooks():
    names = {p.name for p in NOTEBOOKS}
    assert "01_quickstart.ipynb" in names
