"""Control set of a tabulated controller: 100^3 grid x 100 time slices, rover error growth.

Error |e| <= (0.1 t, 0.1 t, 0.02 t) for t in [0, 5] s (the lights-off rover), grid
[0, 20] x [-5, 5] x [-pi, pi) (theta periodic), a smooth random table on the grid
extended by the largest error. Peers measured in the same run:

* the per-node loop of the reference implementation (min/max over the table nodes of
  the touched cells, one node at a time), timed on a random sample of nodes and
  extrapolated to the whole grid;
* scipy.ndimage's minimum/maximum_filter (C, no provenance, no outward rounding).

    python benchmarks/control_set_tabulated.py [--n 100] [--slices 100]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
from scipy import ndimage

import rovercore as rc
from _rover_table import smooth_rover_table


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--slices", type=int, default=100)
    args = ap.parse_args()


    n = args.n
    grid, tg, ctrl = smooth_rover_table(n)
    dx = grid.spacing
    table = np.asarray(ctrl.table).reshape(tg.shape)
    err = rc.GrowingBoxError([0.1, 0.1, 0.02])
    times = np.linspace(0, 5, args.slices)

    t0 = time.perf_counter()
    cs = rc.control_set(ctrl, err, grid, times)
    cs.lo.block_until_ready()
    t_ours = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    # peer 1: the per-node loop, on a sample of nodes of the last slice
    rng = np.random.default_rng(0)
    k = 300
    nodes = np.stack([rng.integers(0, s, k) for s in grid.shape], -1)
    ebar = err(times[-1])
    t0 = time.perf_counter()
    loop_lo = []
    for node in nodes:
        idx = []
        for a in range(3):
            x = grid.axes[a][node[a]]
            j0 = int(np.floor((x - ebar[a] - tg.lo[a]) / tg.spacing[a] + 1e-6))
            j1 = int(np.ceil((x + ebar[a] - tg.lo[a]) / tg.spacing[a] - 1e-6))
            js = np.arange(j0, j1 + 1)
            idx.append(np.mod(js, tg.shape[a]) if tg.is_periodic(a) else js)
        loop_lo.append(table[np.ix_(*idx)].min())
    t_loop_node = (time.perf_counter() - t0) / k
    t_loop = t_loop_node * grid.size * args.slices
    ours_lo = np.asarray(cs.lo[-1, ..., 0])[tuple(nodes.T)]
    agree = np.allclose(ours_lo, np.array(loop_lo))

    # peer 2: scipy.ndimage filters (values only)

    t0 = time.perf_counter()
    for t in times:
        e = err(t)
        size = [int(2 * np.ceil(e[a] / dx[a] - 1e-6) + 1) for a in range(3)]
        ndimage.minimum_filter(table, size=size, mode=("nearest", "nearest", "wrap"))
        ndimage.maximum_filter(table, size=size, mode=("nearest", "nearest", "wrap"))
    t_scipy = time.perf_counter() - t0

    print(f"control set of a {n}^3 table x {args.slices} time slices (lo, hi and provenance)")
    print(f"  rovercore (JAX separable windows): {t_ours:8.2f} s   peak RSS {peak:.0f} MB")
    print(f"  per-node loop (extrapolated from {k} nodes): {t_loop:8.0f} s  -> {t_loop / t_ours:.0f}x")
    print(f"  scipy.ndimage min+max filters (no provenance): {t_scipy:8.2f} s  -> {t_scipy / t_ours:.2f}x")
    print(f"  sampled nodes agree with the loop: {agree}")


if __name__ == "__main__":
    main()
