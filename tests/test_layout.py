"""The package's layering (ARCHITECTURE.md): the compiled core never imports the shell."""

from __future__ import annotations

import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import jaxneedle

ROOT = Path(__file__).resolve().parents[1]

#: The host-side shell (ARCHITECTURE.md, "Shell").
SHELL = {
    "jaxneedle.simulator",
    "jaxneedle.render",
    "jaxneedle.detect",
    "jaxneedle.dlc",
    "jaxneedle.overlay",
    "jaxneedle.experiments",
    "jaxneedle.regrasp",
    "jaxneedle.bench",
    "jaxneedle.demo",
    "jaxneedle.cli",
    "jaxneedle.xla_cache",
    "jaxneedle.__main__",
}


def _modules() -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages(jaxneedle.__path__, "jaxneedle.") if m.name)


def test_the_shell_list_names_real_modules():
    assert SHELL <= set(_modules())


def test_the_core_never_imports_the_shell():
    core = [m for m in _modules() if m not in SHELL]
    assert "jaxneedle.filter" in core and "jaxneedle.api" in core
    script = (
        "import importlib, json, sys\n"
        f"for name in {core!r}:\n"
        "    importlib.import_module(name)\n"
        f"print(json.dumps(sorted(set(sys.modules) & set({sorted(SHELL)!r}))))\n"
    )
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == []


def test_every_public_name_is_listed_by_dir():
    """``dir(jaxneedle)`` (tab completion) includes the lazily loaded shell names."""
    import jaxneedle

    assert set(jaxneedle.__all__) <= set(dir(jaxneedle))
