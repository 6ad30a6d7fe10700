"""A persistent cache of compiled filters (JAX's compilation cache), for the shell.

Every new process compiles its filter again: most of the 24 s (``2pt+em``) to 44 s
(``robust``) that ``jaxneedle track`` takes on a 60-frame sequence on a 2-core CPU
(README, Command line, has the figures with the cache).  JAX can keep the
compiled programs on disk; a later process with the same model, shapes and JAX version
loads them instead.  The command line turns this on (``--no-cache`` turns it off,
``--cache-dir`` moves it); a Python user calls ``enable()`` once, before the first
filter runs.  The library itself never changes JAX's global configuration.

The cache is bounded (``DEFAULT_MAX_BYTES``, least recently used entries go first),
which also makes JAX take a file lock around each read and write (the ``filelock``
package): without it, a process reading an entry that another one is writing can load
a truncated program.  Without ``filelock`` installed, ``enable`` leaves the cache off.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Environment variable naming the cache folder (the default of ``enable``).
ENV_DIR = "JAXNEEDLE_CACHE_DIR"
#: Size limit of the cache folder (bytes); the programs of one ``track`` run take 1-3 MB.
DEFAULT_MAX_BYTES = 2 * 2**30


def default_dir() -> Path:
    """``$JAXNEEDLE_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxneedle/xla``, else
    ``~/.cache/jaxneedle/xla``."""
    explicit = os.environ.get(ENV_DIR)
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxneedle" / "xla"


def enable(
    cache_dir: str | os.PathLike | None = None, *, max_bytes: int = DEFAULT_MAX_BYTES
) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``cache_dir``.

    Call it before the first filter is compiled (JAX reads the setting once).

    Args:
      cache_dir: the folder (created); None: ``default_dir()``.
      max_bytes: the folder's size limit, > 0.

    Returns:
      The folder in use: a folder JAX was already configured with is kept (and
      returned) as it is.  None when the cache stays off because ``filelock`` is not
      installed.

    Raises:
      ValueError: ``max_bytes`` is not a positive integer.
      OSError: the folder cannot be created.
    """
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes <= 0:
        raise ValueError(f"max_bytes: expected a positive integer, got {max_bytes!r}")
    import jax

    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return Path(configured)
    try:
        import filelock  # noqa: F401  (JAX's cache takes its lock through it)
    except ImportError:
        return None
    path = Path(cache_dir).expanduser() if cache_dir is not None else default_dir()
    path.mkdir(parents=True, exist_ok=True)
    if not os.access(path, os.W_OK | os.X_OK):
        raise PermissionError(13, "not writable", str(path))
    jax.config.update("jax_compilation_cache_max_size", int(max_bytes))
    # Every compiled program, however quick to compile: a ``track`` run is about a
    # hundred of them (the step, the automatic start, small helpers), most of them small.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path
