"""rovercore's HJ solver against hj_reachability on two problems, side by side in one process.

* taxiing closed loop (paper section 6.1): [-11, 11] x [100, 250] x [-0.49, 0.49], horizon
  20 s, error bound (1 m, 0.05 rad), failure |p_x| >= 10, u = tan(a p_x_hat + b theta_hat)
  with exact corner errors;
* Air3D (REFERENCE 1.4): [-6, 20] x [-10, 10] x [0, 2 pi) (psi periodic), horizon 2.8 s.

Both BRTs with WENO5 + TVD-RK3, CFL 0.75 on the same n^3 grid (``--shape`` for another). Each
solver is called once to compile, then ``--repeats`` times more, rovercore and
hj_reachability alternating so that both see the same host load; the ratio uses each
solver's fastest steady call. The host's load average is printed with every case.

    python benchmarks/solver_vs_hj_reachability.py --n 61
    python benchmarks/solver_vs_hj_reachability.py --n 76 --n 101
    python benchmarks/solver_vs_hj_reachability.py --n 76 --case air3d --shape 76 60 75
    python benchmarks/solver_vs_hj_reachability.py --n 101 --horizon-fraction 0.25   # a quarter of each horizon
"""

from __future__ import annotations

import resource

import numpy as np
from _solver_runs import (AIR3D_T, TAXI_T, air3d_hj, air3d_rovercore, commit, grid_sizes, load, taxi_hj,
                          taxi_rovercore, timed)

CASES = {"taxi": (taxi_rovercore, taxi_hj), "air3d": (air3d_rovercore, air3d_hj)}


def peak_rss_mb() -> float:
    """This process's peak resident memory (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def compare(case: str, shape, repeats: int, fraction: float = 1.0) -> dict:
    """One case on one grid: first-call and best steady seconds of both solvers, V(x0), masks."""
    ours, theirs = CASES[case]
    size = tuple(shape) if case == "air3d" else shape[0]  # the taxiing case runs on n^3 grids
    horizon = fraction * (TAXI_T if case == "taxi" else AIR3D_T)
    run_rc, run_hj = ours(size, horizon=horizon)[0], theirs(size, horizon=horizon)
    before = load()
    (v_rc, x0_rc, steps), first_rc = timed(run_rc)
    (v_hj, x0_hj), first_hj = timed(run_hj)
    steady_rc, steady_hj = [], []
    for _ in range(repeats):
        steady_rc.append(timed(run_rc)[1])
        steady_hj.append(timed(run_hj)[1])
    v_rc, v_hj = np.asarray(v_rc), np.asarray(v_hj)
    return {"case": case, "shape": list(shape), "horizon_s": horizon, "steps": int(steps), "load_before": before,
            "load_after": load(),
            "first_call_s": {"rovercore": first_rc, "hj_reachability": first_hj},
            "steady_s": {"rovercore": min(steady_rc), "hj_reachability": min(steady_hj)},
            "steady_all_s": {"rovercore": steady_rc, "hj_reachability": steady_hj},
            "speedup_steady": min(steady_hj) / min(steady_rc), "speedup_first_call": first_hj / first_rc,
            "V_x0": {"rovercore": float(x0_rc), "hj_reachability": float(x0_hj)},
            "abs_dV_x0": abs(float(x0_rc) - float(x0_hj)),
            "brt_nodes_differ": int(((v_rc <= 0) != (v_hj <= 0)).sum()),
            "max_abs_dV": float(np.abs(v_rc - v_hj).max()), "peak_rss_mb": peak_rss_mb()}


def main():
    def extra(ap):
        ap.add_argument("--case", choices=sorted(CASES), action="append", help="repeatable; default both")
        ap.add_argument("--shape", type=int, nargs=3, help="air3d grid (overrides --n for it)")
        ap.add_argument("--repeats", type=int, default=2, help="steady calls per solver (default 2)")
        ap.add_argument("--horizon-fraction", type=float, default=1.0,
                        help="solve this fraction of each horizon (same steps per second; default 1)")

    sizes, args = grid_sizes(__doc__, extra)
    print(f"commit {commit()}")
    for n in sizes:
        for case in args.case or ["taxi", "air3d"]:
            shape = tuple(args.shape) if case == "air3d" and args.shape else (n, n, n)
            r = compare(case, shape, args.repeats, args.horizon_fraction)
            node = np.prod(shape)
            print(f"\n{case} {'x'.join(map(str, shape))} grid, horizon {r['horizon_s']:.2f} s, {r['steps']} RK3 steps "
                  f"({r['load_before']})")
            for who in ("rovercore", "hj_reachability"):
                st = r["steady_s"][who]
                print(f"  {who:15s}: first call {r['first_call_s'][who]:7.2f} s, steady {st:7.2f} s "
                      f"({1e9 * st / (3 * r['steps'] * node):5.2f} ns per node and stage; all "
                      f"{', '.join(f'{t:.2f}' for t in r['steady_all_s'][who])}), V(x0) = {r['V_x0'][who]:.6f}")
            print(f"  speed-up (steady) {r['speedup_steady']:.2f}x, (first call) {r['speedup_first_call']:.2f}x")
            print(f"  |dV(x0)| = {r['abs_dV_x0']:.2e}, BRT masks differ at {r['brt_nodes_differ']} of {node} nodes, "
                  f"max |dV| = {r['max_abs_dV']:.2e}")
            print(f"  peak RSS {r['peak_rss_mb']:.0f} MB; after: {r['load_after']}")


if __name__ == "__main__":
    main()
