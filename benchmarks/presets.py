"""Per-frame time of every preset at N = 5000 (offline ``track``, online ``Tracker``
p50 / p99), as ratios to the paper's 0.03 s budget, with the compile time of each.

Usage: ``python benchmarks/presets.py [--quick] [--out DIR]``
"""

from _common import main

if __name__ == "__main__":
    raise SystemExit(main("presets", __doc__.splitlines()[0]))
