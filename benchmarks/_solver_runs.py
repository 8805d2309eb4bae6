"""What the HJ-solver benchmarks share: their command line, the timing of a solve, the load of
the host, and the two problems solved side by side with hj_reachability (taxiing, Air3D)."""

from __future__ import annotations

import argparse
import os
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# taxiing closed loop (paper section 6.1): u = tan(a p_x_hat + b theta_hat), exact corner errors
TAXI_GAINS, TAXI_V, TAXI_EBAR = (-0.013, -0.44), 5.0, (1.0, 0.05)
TAXI_LO, TAXI_HI, TAXI_T = (-11.0, 100.0, -0.49), (11.0, 250.0, 0.49), 20.0
TAXI_X0 = np.array([0.0, 100.0, 0.0])
# Air3D (Mitchell's pursuit-evasion, REFERENCE 1.4): relative (x, y, psi), psi periodic
AIR3D_LO, AIR3D_HI, AIR3D_T = (-6.0, -10.0, 0.0), (20.0, 10.0, 2 * np.pi), 2.8
AIR3D_X0 = np.array([6.0, 3.0, 1.0])


def grid_sizes(doc: str, extra=None) -> list[int]:
    """Nodes per axis from ``--n`` (repeatable; default 61), after printing JAX's devices.
    ``extra(parser)`` adds options; then ``(sizes, args)`` is returned instead."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, action="append", help="nodes per axis (repeatable); default 61")
    if extra is not None:
        extra(ap)
    args = ap.parse_args()
    print(f"jax {jax.__version__}, devices {jax.devices()}")
    sizes = args.n or [61]
    return (sizes, args) if extra is not None else sizes


def timed_twice(solve):
    """(result of the second call, [seconds of the first call (compiles), of the second])."""
    times = []
    for _ in range(2):
        t = time.perf_counter()
        out = jax.block_until_ready(solve())
        times.append(time.perf_counter() - t)
    return out, times


def timed(solve) -> tuple[object, float]:
    """(result, wall seconds) of one call."""
    t = time.perf_counter()
    out = jax.block_until_ready(solve())
    return out, time.perf_counter() - t


def load() -> str:
    """The host's 1/5/15-minute load averages and core count, as ``uptime`` reports them."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f} on {os.cpu_count()} cores"


def commit() -> str:
    """The repository's HEAD (short hash; '+dirty' with uncommitted changes to tracked files)."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=root).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "src", "benchmarks"], cwd=root).returncode != 0
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# ----------------------------------------------------------------------------- problems
def taxi_rovercore(n: int, settings=None, horizon=None):
    """rovercore's taxiing BRT on n^3 over ``horizon`` s (default 20): (solve() -> (values, V(x0), steps),
    ham, grid, l)."""
    T = TAXI_T if horizon is None else horizon
    from rovercore.cases import taxinet
    from rovercore.closed_loop import closed_loop_hamiltonian
    from rovercore.hj import solve

    cfg = taxinet.TaxiNetConfig(grid=(n, n, n), bound=TAXI_EBAR, gains=TAXI_GAINS, progress=False)
    dyn, ctrl, grid, failure, x0 = taxinet.problem(cfg)
    ham = closed_loop_hamiltonian(dyn, T, controller=ctrl, error=taxinet.error_box(cfg, 3), n=3)

    def run():
        vf = solve(ham, grid, failure, [0.0, -T], accuracy="very_high", settings=settings, progress=False)
        return vf.values[-1], vf.at(x0), vf.metadata["steps"]

    return run, ham, grid, failure


def taxi_hj(n: int, horizon=None):
    """hj_reachability's taxiing BRT on n^3 over ``horizon`` s (default 20): solve() -> (values, V(x0))."""
    T = TAXI_T if horizon is None else horizon
    import hj_reachability as hj  # deferred: hj_reachability is an optional dependency (the oracle)

    a, b = TAXI_GAINS

    class TaxiClosedLoop(hj.ControlAndDisturbanceAffineDynamics):
        """The closed loop with the exact corner Hamiltonian, as hj_reachability dynamics."""

        def __init__(self):
            box = hj.sets.Box(jnp.zeros(1), jnp.zeros(1))
            super().__init__("max", "min", box, box)

        def _u_range(self, state):
            base = a * state[0] + b * state[2]
            r = abs(a) * TAXI_EBAR[0] + abs(b) * TAXI_EBAR[1]
            return jnp.tan(base - r), jnp.tan(base + r)

        def open_loop_dynamics(self, state, time):
            return jnp.array([TAXI_V * jnp.sin(state[2]), TAXI_V * jnp.cos(state[2]), 0.0])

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
        hj.sets.Box(jnp.array(TAXI_LO), jnp.array(TAXI_HI)), (n, n, n))
    l = 10.0 - jnp.abs(grid.states[..., 0])
    settings = hj.SolverSettings.with_accuracy("very_high",
                                               hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    dyn = TaxiClosedLoop()

    def run():
        v = hj.step(settings, dyn, grid, 0.0, l, -T, progress_bar=False)
        return v, grid.interpolate(v, jnp.asarray(TAXI_X0))

    return run


def air3d_rovercore(shape, settings=None, horizon=None):
    """rovercore's Air3D BRT on ``shape`` over ``horizon`` s (default 2.8): (solve() -> (values, V(x0),
    steps), ham, grid, l)."""
    T = AIR3D_T if horizon is None else horizon
    import rovercore as rc

    dyn = rc.ControlAffineDynamics(
        lambda x, t: jnp.array([-5.0 + 5.0 * jnp.cos(x[2]), 5.0 * jnp.sin(x[2]), 0.0 * x[0]]),
        lambda x, t: jnp.array([[x[1]], [-x[0]], [-1.0 + 0.0 * x[0]]]), [-1.0], [1.0],
        Gd=lambda x, t: jnp.array([[0.0], [0.0], [1.0]]), d_lo=[-1.0], d_hi=[1.0], control="max",
        disturbance="min")
    g = rc.Grid(list(AIR3D_LO), list(AIR3D_HI), shape, periodic_dims=2)
    l = np.linalg.norm(g.states()[..., :2], axis=-1) - 5
    ham = dyn.hamiltonian(3)

    def run():
        vf = rc.solve(ham, g, l, [0.0, -T], accuracy="very_high", settings=settings, progress=False)
        return vf.values[-1], vf.at(AIR3D_X0), vf.metadata["steps"]

    return run, ham, g, l


def air3d_hj(shape, horizon=None):
    """hj_reachability's Air3D BRT on ``shape`` over ``horizon`` s (default 2.8): solve() -> (values, V(x0))."""
    T = AIR3D_T if horizon is None else horizon
    import hj_reachability as hj

    class Air3d(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self):
            box = hj.sets.Box(jnp.array([-1.0]), jnp.array([1.0]))
            super().__init__("max", "min", box, box)

        def open_loop_dynamics(self, s, t):
            return jnp.array([-5.0 + 5.0 * jnp.cos(s[2]), 5.0 * jnp.sin(s[2]), 0.0])

        def control_jacobian(self, s, t):
            return jnp.array([[s[1]], [-s[0]], [-1.0]])

        def disturbance_jacobian(self, s, t):
            return jnp.array([[0.0], [0.0], [1.0]])

    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array(AIR3D_LO), jnp.array(AIR3D_HI)), tuple(shape), periodic_dims=2)
    v0 = jnp.linalg.norm(grid.states[..., :2], axis=-1) - 5
    ss = hj.SolverSettings.with_accuracy("very_high", hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    dyn = Air3d()

    def run():
        v = hj.step(ss, dyn, grid, 0.0, v0, -T, progress_bar=False)
        return v, grid.interpolate(v, jnp.asarray(AIR3D_X0))

    return run
