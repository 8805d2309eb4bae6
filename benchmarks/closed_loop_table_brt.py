"""A table controller's BRT under growing error: rovercore's solver against hj_reachability.

The rover's kind of solve: Dubins car (v = 1 m/s, |w| <= 1), the seven rover obstacles,
a smooth table controller on [0, 20] x [-5, 5] x [-pi, pi) and its control set under the
error bound (0.1, 0.1, 0.02) t (100 time slices over 5 s), WENO5 + TVD-RK3, CFL 0.75,
BRT, horizon 5 s. hj_reachability gets the same boxes through its Dynamics interface
(the node's box at forward time: the slice of the interval [t_k, t_k+1] holding it, as
rovercore reads them; the peer is the one of tests/test_closed_loop_oracle.py). Both run in this process on the same grid, each twice (the first call
compiles); the ratio uses the second call. rovercore also runs with its discrete
maximum-principle limiter (what the rover case uses; hj_reachability has none).

    python benchmarks/closed_loop_table_brt.py              # 61^3
    python benchmarks/closed_loop_table_brt.py --n 100      # the rover's grid
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rovercore as rc
from rovercore.cases.rover import failure
from rovercore.closed_loop import closed_loop_hamiltonian
from rovercore.hj import solve
from rovercore.systems import dubins_car
from _rover_table import smooth_rover_table
from _solver_runs import grid_sizes, timed_twice

T = 5.0
RATE = (0.1, 0.1, 0.02)


def problem(n: int):
    grid, _, ctrl = smooth_rover_table(n)
    dyn = dubins_car(1.0, 1.0)
    err = rc.GrowingBoxError(list(RATE))
    cs = rc.control_set(ctrl, err, grid, np.linspace(0.0, T, 100), dynamics=dyn, progress=False)
    l0 = np.asarray(jax.vmap(failure)(jnp.asarray(grid.states(np.float32).reshape(-1, 3)))).reshape(grid.shape)
    return grid, dyn, cs, l0


def run_rovercore(grid, dyn, cs, l0, max_principle: bool):
    ham = closed_loop_hamiltonian(dyn, T, control_set=cs, n=3)
    vf, times = timed_twice(lambda: solve(ham, grid, l0, [0.0, -T], accuracy="very_high",
                                          max_principle=max_principle, progress=False))
    return np.asarray(vf.values[-1]), times, vf.metadata["steps"]


def run_hj(grid, cs, l0):
    import hj_reachability as hj  # deferred: the optional peer, needed only for this comparison

    # the peer is the oracle test's (tests/test_closed_loop_oracle.py): one definition of it
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_closed_loop_oracle import hj_table_loop, hj_tube_settings

    dyn, hg = hj_table_loop(grid, cs, T)
    settings = hj_tube_settings("very_high", l0)  # the same tube (the variational inequality)
    v, times = timed_twice(lambda: hj.step(settings, dyn, hg, 0.0, jnp.asarray(l0), -T, progress_bar=False))
    return np.asarray(v), times


def main():
    for n in grid_sizes(__doc__):
        grid, dyn, cs, l0 = problem(n)
        v_rc, t_rc, steps = run_rovercore(grid, dyn, cs, l0, False)
        v_lim, t_lim, _ = run_rovercore(grid, dyn, cs, l0, True)
        v_hj, t_hj = run_hj(grid, cs, l0)
        near = np.abs(v_hj) < 1.0
        print(f"\n{n}^3 grid, control set of 100 slices, {steps} RK3 steps (rovercore)")
        print(f"  rovercore            : first call {t_rc[0]:7.2f} s, steady {t_rc[1]:7.2f} s")
        print(f"  rovercore + limiter  : first call {t_lim[0]:7.2f} s, steady {t_lim[1]:7.2f} s")
        print(f"  hj_reachability      : first call {t_hj[0]:7.2f} s, steady {t_hj[1]:7.2f} s")
        print(f"  speed-up (steady) {t_hj[1] / t_rc[1]:.2f}x, with the limiter {t_hj[1] / t_lim[1]:.2f}x")
        print(f"  rovercore vs hj_reachability: BRT masks differ at {int(((v_rc <= 0) != (v_hj <= 0)).sum())} "
              f"of {v_hj.size} nodes, median |dV| (|V| < 1) {np.median(np.abs(v_rc - v_hj)[near]):.1e}")


if __name__ == "__main__":
    main()
