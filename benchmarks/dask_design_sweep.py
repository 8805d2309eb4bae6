"""Design sweep of 21 x 21 taxiing controllers: in-process (serial) vs a Dask LocalCluster.

Both runs go through the same unit function (rovercore.cases.taxinet.design_unit); the
script prints wall times, the speed-up and whether the two value tables are identical.
Numbers are printed, not asserted.

    .venv/bin/python benchmarks/dask_design_sweep.py [--n 21] [--workers N] [--scheduler ADDRESS]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace

import numpy as np

from rovercore import parallel
from rovercore.cases import taxinet


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=21, help="values of a and of b (n x n controllers)")
    ap.add_argument("--workers", type=int, default=os.cpu_count(), help="local cluster worker processes")
    ap.add_argument("--scheduler", default="local", help="'local' or the address of an existing cluster")
    args = ap.parse_args()

    base = replace(taxinet.TaxiNetConfig(), design_n=(args.n, args.n), progress=False)
    bound = (1.0, 0.05)
    rows = []
    results = {}
    for label, sched in (("serial (in-process)", "inprocess"), (f"dask {args.scheduler}", args.scheduler)):
        cfg = replace(base, scheduler=sched)
        with tempfile.TemporaryDirectory() as d:
            if sched == "local":
                os.environ.pop("DASK_SCHEDULER_ADDRESS", None)
            t0 = time.perf_counter()
            a, b, units = taxinet.design_units(cfg, bound)
            res = parallel.run_units(taxinet.design_unit, units, d, key="bench", scheduler=sched,
                                     n_workers=args.workers, progress=False, min_cluster_units=1)
            wall = time.perf_counter() - t0
        res.raise_failed()
        results[label] = np.concatenate([res.results[u.name]["value_x0"] for u in units])
        rows.append((label, wall, res.timings))
    ref = rows[0][1]
    print(f"design sweep {args.n} x {args.n} = {args.n ** 2} controllers, {len(units)} units, "
          f"grid {base.design_grid}, {base.accuracy}, {os.cpu_count()} cores")
    for label, wall, t in rows:
        print(f"  {label:<22} {wall:8.2f} s  (cluster start {t['setup_s']:.1f} s, sum of unit times "
              f"{t['compute_sum_s']:.1f} s)  speed-up vs serial {ref / wall:5.2f}x")
    a, b = results.values()
    print(f"  identical value tables: {np.array_equal(a, b)} (max |diff| {np.max(np.abs(a - b)):.2e})")


if __name__ == "__main__":
    main()
