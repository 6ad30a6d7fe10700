"""Sequences of different lengths reuse one compiled executable
(``jaxneedle.api.compile_count()`` before and after every ``track`` call).

Usage: ``python benchmarks/recompile.py [--quick] [--out DIR]``
"""

from _common import main

if __name__ == "__main__":
    raise SystemExit(main("recompile", __doc__.splitlines()[0]))
