"""The cost of per-node control sets under state-dependent bounds, against the global box.

Two grids: 61 x 61 on the taxiing plane (cross-track error p in [-10, 10] m, heading theta in
[-30, 30] deg, in rad) and the rover's 100^3 ([0, 20] x [-5, 5] x [-pi, pi), theta periodic).
Two bounds on each: a GridError on the verification grid itself (values growing with |p| or
|y|) and a RegionError of three bins of that component. Controllers: an analytic law declared
monotone (corners) and a table (touched cells; on the rover a smooth random table, as the
other table benchmarks use), each node's own box; on the plane also a small ReLU network
(CROWN cells), whose boxes are rounded up to levels. For each: the time of ``node_boxes`` (the neighbourhood sups),
of the whole per-node ``control_set`` (node boxes, quantisation, range_bounds per level box,
gather), and of the global box's control set (the sup of the bound over the grid), each the
second of two calls (the first compiles). Time-invariant bounds (one slice).

    python benchmarks/state_control_sets.py            # both grids
    python benchmarks/state_control_sets.py --small    # 61 x 61 only
"""

from __future__ import annotations

import os
import sys
import time

import jax.numpy as jnp
import numpy as np

import rovercore as rc
from rovercore.bounds.control_set import control_set
from rovercore.bounds.state_sets import node_boxes
from rovercore.perception import error_sup
from _rover_table import smooth_rover_table


def _timed(fn):
    fn()
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _bounds(grid, axis, lo_vals, hi_vals, edges):
    """A GridError growing from ``lo_vals`` (n,) at x_axis = 0 to ``hi_vals`` at the largest
    |x_axis|, and a RegionError of three bins of that axis (hi, lo, hi)."""
    x = grid.states()[..., axis]
    w = (np.abs(x) / np.abs(x).max())[..., None]
    lo_vals, hi_vals = np.asarray(lo_vals, float), np.asarray(hi_vals, float)
    boxes = np.stack([hi_vals, lo_vals, hi_vals])
    return {"GridError": rc.GridError(grid, lo_vals + (hi_vals - lo_vals) * w),
            "RegionError": rc.RegionError([axis], [edges], boxes)}


def run(name, grid, controllers, bounds):
    print(f"{name}: grid {grid.shape} ({int(np.prod(grid.shape))} nodes), load {os.getloadavg()[0]:.1f}")
    for bname, err in bounds.items():
        t_nb, _ = _timed(lambda: node_boxes(err, grid, [0.0]))
        for cname, ctrl in controllers.items():
            t_cs, cs = _timed(lambda: control_set(ctrl, err, grid, progress=False))
            box = rc.BoxError(error_sup(err, 0.0, 0.0, grid.ndim))
            t_g, _ = _timed(lambda: control_set(ctrl, box, grid, progress=False))
            path = "own box per node" if "own box" in cs.method else cs.method.split("(")[-2].rstrip(") ")
            print(f"  {bname:11s} {cname:9s} node_boxes {t_nb:6.2f} s  per-node set {t_cs:6.2f} s "
                  f"[{path}]  global-box set {t_g:6.2f} s")


def main(argv):
    g2 = rc.Grid([-10.0, -np.deg2rad(30)], [10.0, np.deg2rad(30)], [61, 61])
    taxi = {"monotone": rc.AnalyticController(lambda xh: jnp.array([-0.74 * xh[0] - 44.2 * xh[1]]),
                                              monotone=True)}
    tg = rc.Grid([-14.0, -np.deg2rad(45)], [14.0, np.deg2rad(45)], [81, 81])
    S = tg.states()
    taxi["table"] = rc.TabulatedController(tg, np.clip(-0.74 * S[..., 0] - 44.2 * S[..., 1], -10, 10))
    rng = np.random.default_rng(0)
    taxi["mlp"] = rc.MLPController([(rng.normal(size=(16, 2)) * [0.2, 5.0], rng.normal(size=16)),
                                    (rng.normal(size=(1, 16)), np.zeros(1))], ("relu", "identity"), 2)
    run("taxiing plane", g2, taxi, _bounds(g2, 0, [1.7, np.deg2rad(3)], [3.5, np.deg2rad(9)], [-8.0, 8.0]))
    if "--small" in argv:
        return
    g3, _, table = smooth_rover_table(100)
    rover = {"monotone": rc.AnalyticController(lambda xh: jnp.array([-0.5 * xh[1] - 0.8 * xh[2]]), monotone=True),
             "table": table}
    run("rover", g3, rover, _bounds(g3, 1, [0.1, 0.1, 0.02], [0.5, 0.5, 0.1], [-2.5, 2.5]))


if __name__ == "__main__":
    main(sys.argv[1:])
