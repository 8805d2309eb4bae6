"""rovercore's HJ solver against hj_reachability on the taxiing closed loop (paper section 6.1).

3-D grid over [-11, 11] x [100, 250] x [-0.49, 0.49], WENO5 + TVD-RK3, CFL 0.75, BRT,
horizon 20 s, error bound (1 m, 0.05 rad), failure |p_x| >= 10, u = tan(a p_x_hat +
b theta_hat) with exact corner errors. Both solvers run in this process on the same
grid; each is timed twice (the first call includes compilation, the second is the
steady state) and the ratio uses the steady state.

    python benchmarks/solver_vs_hj_reachability.py --n 61
    python benchmarks/solver_vs_hj_reachability.py --n 76 --n 101
"""

from __future__ import annotations

import resource

import jax.numpy as jnp
import numpy as np
from _solver_runs import grid_sizes, timed_twice

from rovercore.cases import taxinet
from rovercore.closed_loop import closed_loop_hamiltonian
from rovercore.hj import solve

A, B, V, EBAR = -0.013, -0.44, 5.0, (1.0, 0.05)
LO, HI, T = (-11.0, 100.0, -0.49), (11.0, 250.0, 0.49), 20.0
X0 = np.array([0.0, 100.0, 0.0])


def peak_rss_mb() -> float:
    """This process's peak resident memory (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_hj(n: int):
    """hj_reachability's BRT on an n^3 grid: (values, V(x0), [first-call s, steady s])."""
    import hj_reachability as hj  # deferred: hj_reachability is an optional dependency (the oracle)

    class TaxiClosedLoop(hj.ControlAndDisturbanceAffineDynamics):
        """The closed loop with the exact corner Hamiltonian, as hj_reachability dynamics."""

        def __init__(self):
            box = hj.sets.Box(jnp.zeros(1), jnp.zeros(1))
            super().__init__("max", "min", box, box)

        def _u_range(self, state):
            base = A * state[0] + B * state[2]
            r = abs(A) * EBAR[0] + abs(B) * EBAR[1]
            return jnp.tan(base - r), jnp.tan(base + r)

        def open_loop_dynamics(self, state, time):
            return jnp.array([V * jnp.sin(state[2]), V * jnp.cos(state[2]), 0.0])

        def control_jacobian(self, state, time):
            return jnp.array([[0.0], [0.0], [1.0]])

        def disturbance_jacobian(self, state, time):
            return jnp.zeros((3, 1))

        def hamiltonian(self, state, time, value, grad_value):
            lo, hi = self._u_range(state)
            return grad_value @ self.open_loop_dynamics(state, time) + jnp.minimum(grad_value[2] * lo,
                                                                                   grad_value[2] * hi)

        def partial_max_magnitudes(self, state, time, value, grad_value_box):
            lo, hi = self._u_range(state)
            f = self.open_loop_dynamics(state, time)
            return jnp.array([jnp.abs(f[0]), jnp.abs(f[1]), jnp.maximum(jnp.abs(lo), jnp.abs(hi))])

    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array(LO), jnp.array(HI)), (n, n, n))
    l = 10.0 - jnp.abs(grid.states[..., 0])
    settings = hj.SolverSettings.with_accuracy("very_high",
                                               hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    dyn = TaxiClosedLoop()
    v, times = timed_twice(lambda: hj.step(settings, dyn, grid, 0.0, l, -T, progress_bar=False))
    return np.asarray(v), float(grid.interpolate(v, jnp.asarray(X0))), times


def run_rovercore(n: int):
    """rovercore's BRT on an n^3 grid: (values, V(x0), [first-call s, steady s], RK3 steps)."""
    cfg = taxinet.TaxiNetConfig(grid=(n, n, n), bound=EBAR, gains=(A, B), progress=False)
    dyn, ctrl, grid, failure, x0 = taxinet.problem(cfg)
    ham = closed_loop_hamiltonian(dyn, T, controller=ctrl, error=taxinet.error_box(cfg, 3), n=3)
    vf, times = timed_twice(lambda: solve(ham, grid, failure, [0.0, -T], accuracy="very_high", progress=False))
    return np.asarray(vf.values[-1]), float(vf.at(x0)), times, vf.metadata["steps"]


def main():
    for n in grid_sizes(__doc__):
        v_rc, x0_rc, t_rc, steps = run_rovercore(n)
        mem_rc = peak_rss_mb()
        v_hj, x0_hj, t_hj = run_hj(n)
        mem_all = peak_rss_mb()
        differ = float(np.mean((v_rc <= 0) != (v_hj <= 0)))
        print(f"\n{n}^3 grid, {steps} RK3 steps")
        print(f"  rovercore       : first call {t_rc[0]:7.2f} s, steady {t_rc[1]:7.2f} s, V(x0) = {x0_rc:.6f}")
        print(f"  hj_reachability : first call {t_hj[0]:7.2f} s, steady {t_hj[1]:7.2f} s, V(x0) = {x0_hj:.6f}")
        print(f"  speed-up (steady) {t_hj[1] / t_rc[1]:.2f}x, (first call) {t_hj[0] / t_rc[0]:.2f}x")
        print(f"  |dV(x0)| = {abs(x0_rc - x0_hj):.2e}, BRT masks differ at {100 * differ:.4f} % of nodes, "
              f"max |dV| = {np.abs(v_rc - v_hj).max():.2e}")
        print(f"  peak RSS: after rovercore {mem_rc:.0f} MB, after both {mem_all:.0f} MB")


if __name__ == "__main__":
    main()
