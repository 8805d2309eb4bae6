"""What the two HJ-solver benchmarks share: their command line and the timing of a solve."""

from __future__ import annotations

import argparse
import time

import jax


def grid_sizes(doc: str) -> list[int]:
    """Nodes per axis from ``--n`` (repeatable; default 61), after printing JAX's devices."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, action="append", help="nodes per axis (repeatable); default 61")
    args = ap.parse_args()
    print(f"jax {jax.__version__}, devices {jax.devices()}")
    return args.n or [61]


def timed_twice(solve):
    """(result of the second call, [seconds of the first call (compiles), of the second])."""
    times = []
    for _ in range(2):
        t = time.perf_counter()
        out = jax.block_until_ready(solve())
        times.append(time.perf_counter() - t)
    return out, times
