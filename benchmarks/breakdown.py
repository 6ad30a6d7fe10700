"""One frame at N = 5000 split into noise generation, motion, likelihood, weights,
estimate and resampling, so the hot spot is visible.

Usage: ``python benchmarks/breakdown.py [--quick] [--out DIR]``
"""

from _common import main

if __name__ == "__main__":
    raise SystemExit(main("breakdown", __doc__.splitlines()[0]))
