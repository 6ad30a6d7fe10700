"""Time per frame and peak memory of ``2pt+em`` for N from 1e2 to 1e6 particles.

Usage: ``python benchmarks/scaling.py [--quick] [--out DIR]``
"""

from _common import main

if __name__ == "__main__":
    raise SystemExit(main("scaling", __doc__.splitlines()[0]))
