"""Batched throughput (``track_batch``'s compiled chunk) for B = 1 to 1024 sequences at
constant N * B, in particle-updates per second.

Usage: ``python benchmarks/batched.py [--quick] [--out DIR]``
"""

from _common import main

if __name__ == "__main__":
    raise SystemExit(main("batched", __doc__.splitlines()[0]))
