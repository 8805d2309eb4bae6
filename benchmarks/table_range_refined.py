"""Exact table range on a grid r times finer than the table: residue-class slices vs the gather.

A smooth random n^3 table on the rover's domain (extended by the largest error), the exact
range of its interpolant over the box (0.1 t, 0.1 t, 0.02 t) on a grid ``ratio`` times finer
(``bounds.table.interpolant_range``: every ratio-th node steps by one table node, so each
residue class slices) against the same plans run as one gather over the whole grid (what it
did before), both in this process; printed: seconds per time slice, the ratio, and whether
the two agree bit for bit.

    python benchmarks/table_range_refined.py [--n 100] [--ratio 2] [--slices 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import rovercore as rc
from _rover_table import smooth_rover_table
from rovercore.bounds import table as tb


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--ratio", type=int, default=2)
    ap.add_argument("--slices", type=int, default=3)
    args = ap.parse_args()


    n, r = args.n, args.ratio
    grid, tg, ctrl = smooth_rover_table(n)
    fine = rc.Grid(grid.lo, grid.hi, [(n - 1) * r + 1, (n - 1) * r + 1, n * r], periodic_dims=2)
    err = rc.GrowingBoxError([0.1, 0.1, 0.02])
    ebars = [err(t) for t in np.linspace(5.0 / args.slices, 5.0, args.slices)]
    widths = tb.plan_widths(tg, fine, ebars)

    def ours(e):
        lo, hi = tb.interpolant_range(ctrl, fine, e, -1.0, 1.0, widths)
        return np.asarray(lo), np.asarray(hi)

    def gather(e):
        plans = tb._plans(tg, fine, np.asarray(e, float), widths)
        lo, hi = tb._range(ctrl.table, tuple(p.arrays() for p in plans), (False, False, True), (False,) * 3, widths)
        return np.clip(np.asarray(lo), -1, 1), np.clip(np.asarray(hi), -1, 1)

    res = {}
    for name, fn in (("residue slices", ours), ("gather", gather)):
        fn(ebars[0])  # compile
        t0 = time.perf_counter()
        res[name] = [fn(e) for e in ebars]
        res[name + " s"] = (time.perf_counter() - t0) / len(ebars)
    same = all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
               for a, b in zip(res["residue slices"], res["gather"]))
    print(f"exact range of a {tg.shape} table on a {fine.shape} grid ({r}x finer), {args.slices} slices")
    print(f"  rovercore (residue-class slices): {res['residue slices s']:8.2f} s per slice")
    print(f"  one gather over the grid:         {res['gather s']:8.2f} s per slice  -> "
          f"{res['gather s'] / res['residue slices s']:.1f}x")
    print(f"  bit-identical: {same}")


if __name__ == "__main__":
    main()
