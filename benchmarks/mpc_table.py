"""Rover MPC expert: the batched JAX table against scipy's L-BFGS-B on the same cost.

1. Time of the whole 100^3 table (the rover grid; the case adds a margin of cells
   around it) with the batched solver; target < 5 min on 2 cores.
2. The peer: ``scipy.optimize.minimize`` (L-BFGS-B with bounds, jitted cost and
   gradient, the same three starts), one state at a time on a random sample; states/s
   of both and the ratio.
3. Agreement on that sample: how often the first controls agree within 0.05 rad/s,
   and the largest relative amount by which the batched cost exceeds scipy's.

    python benchmarks/mpc_table.py [--n 100] [--sample 200]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize

import rovercore as rc
from rovercore.cases import rover
from rovercore.cases.rover.mpc import RoverMPC


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--sample", type=int, default=200)
    args = ap.parse_args()
    mpc = RoverMPC(obstacles=rover.OBSTACLES)
    grid = rc.Grid([0, -5, -np.pi], [20, 5, np.pi], [args.n] * 3, periodic_dims=2)
    X = grid.states(np.float32).reshape(-1, 3)
    mpc.table(X[:8192], progress=False)  # compile
    t0 = time.perf_counter()
    u, c = mpc.table(X, progress=False)
    t_table = time.perf_counter() - t0
    print(f"1. batched MPC table, {len(X)} states ({args.n}^3): {t_table:.1f} s = {len(X) / t_table:.0f} states/s "
          f"(target < 300 s)")

    rng = np.random.default_rng(0)
    idx = rng.choice(len(X), args.sample, replace=False)
    J, G = jax.jit(mpc.cost), jax.jit(jax.grad(mpc.cost))
    J(jnp.zeros(5), jnp.asarray(X[0])), G(jnp.zeros(5), jnp.asarray(X[0]))
    agree, worse = 0, []
    t0 = time.perf_counter()
    for i in idx:
        x0 = jnp.asarray(X[i])
        best = min((minimize(lambda v: float(J(jnp.asarray(v, jnp.float32), x0)), np.full(mpc.steps, s * mpc.w_max),
                             jac=lambda v: np.asarray(G(jnp.asarray(v, jnp.float32), x0), float),
                             bounds=[(-mpc.w_max, mpc.w_max)] * mpc.steps, method="L-BFGS-B")
                    for s in mpc.starts), key=lambda r: r.fun)
        agree += abs(best.x[0] - u[i]) < 0.05
        worse.append((c[i] - best.fun) / max(1.0, abs(best.fun)))
    t_peer = (time.perf_counter() - t0) / len(idx)
    print(f"2. scipy L-BFGS-B (3 starts, one state at a time): {1 / t_peer:.0f} states/s -> batched JAX is "
          f"{t_peer * len(X) / t_table:.0f}x faster")
    print(f"3. on {len(idx)} random grid states: first control agrees (|du| < 0.05) for {agree / len(idx):.1%}; "
          f"batched cost worse than scipy's by at most {max(worse):.2e} (relative); better than scipy's on "
          f"{np.mean(np.asarray(worse) < -1e-6):.1%}")


if __name__ == "__main__":
    main()
