"""The closed loop of a table controller under growing error against hj_reachability.

The Air3D comparison (test_air3d) checks the solver on fixed control bounds; here the
bounds come from a ControlSet that changes from node to node and from time slice to
time slice (a table whose control switches from "turn left" to "turn right" inside a
cell, like the rover's MPC, and an error box that grows with time). hj_reachability is
given the same boxes through its own Dynamics interface (its optimal control and its
dissipation bound read them at the node and forward time), so the comparison checks
that verify() solves this PDE, not that the boxes are right (test_table_range does).

The problem is the rover's (obstacle only: leaving the domain is not failure) and
hj_reachability extrapolates at the boundary, so verify() runs with outside="exit", the
same boundary: the comparison is of the two solvers on one PDE.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore.systems import dubins_car

hj = pytest.importorskip("hj_reachability")

LO, HI, SHAPE = (0.0, -4.0, -np.pi), (10.0, 4.0, np.pi), (41, 33, 36)
OBSTACLE = (5.0, 0.3, 1.0)
T = 3.0


def failure(x):
    return jnp.sqrt((x[0] - OBSTACLE[0]) ** 2 + (x[1] - OBSTACLE[1]) ** 2) - OBSTACLE[2]


def problem():
    grid = rc.Grid(LO, HI, SHAPE, periodic_dims=2)
    # the table reaches four cells (1 m) past the grid: the largest error box is 0.9 m
    tg = rc.Grid((LO[0] - 1.0, LO[1] - 1.0, LO[2]), (HI[0] + 1.0, HI[1] + 1.0, HI[2]),
                 (SHAPE[0] + 8, SHAPE[1] + 8, SHAPE[2]), periodic_dims=2)
    X, Y, TH = np.moveaxis(tg.states(np.float32), -1, 0)
    # head for (10, 0), but pass the obstacle on the side the rover is on: the sign flips
    # across y = 0.3 within one cell, and again where the heading error wraps at +-pi
    bearing = np.arctan2(-Y, 10.0 - X) + np.where(Y > OBSTACLE[1], 0.6, -0.6) * (np.abs(X - OBSTACLE[0]) < 3)
    table = np.tanh(4.0 * np.angle(np.exp(1j * (bearing - TH)))).astype(np.float32)
    ctrl = rc.TabulatedController(tg, table)
    dyn = dubins_car(1.0, 1.0)
    err = rc.GrowingBoxError([0.3, 0.3, 0.06])
    cs = rc.control_set(ctrl.with_bounds(range="exact"), err, grid, np.linspace(0.0, T, 13), dynamics=dyn,
                        progress=False)
    return grid, ctrl, dyn, err, cs


def hj_table_loop(grid, cs, horizon=T):
    """(hj_reachability Dynamics, hj Grid) of the Dubins closed loop whose turn rate is anywhere
    in the node's box of ``cs`` at forward time horizon + t (slice k of the interval
    [t_k, t_k+1] holding it, as verify() reads them). Also the peer of benchmarks/closed_loop_table_brt.py."""
    lo_c, hi_c = jnp.asarray(cs.lo)[..., 0], jnp.asarray(cs.hi)[..., 0]
    times = jnp.asarray(cs.times, jnp.float32)
    g_lo, h = jnp.asarray(grid.lo, jnp.float32), jnp.asarray(grid.spacing, jnp.float32)
    n_th = grid.shape[2]

    class TableLoop(hj.Dynamics):
        def __init__(self):
            box = hj.sets.Box(jnp.array([-1.0]), jnp.array([1.0]))
            super().__init__("min", "max", box, hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

        def box(self, state, time):
            # the node's box at forward time horizon + time: the slice of the interval holding it
            i = jnp.round((state - g_lo) / h).astype(jnp.int32)
            i = (i[0], i[1], jnp.mod(i[2], n_th))
            k = jnp.clip(jnp.searchsorted(times, horizon + time, side="right") - 1, 0, times.shape[0] - 2)
            return lo_c[k][i], hi_c[k][i]

        def __call__(self, state, control, disturbance, time):
            return jnp.array([jnp.cos(state[2]), jnp.sin(state[2]), control[0]])

        def optimal_control_and_disturbance(self, state, time, grad_value):
            lo, hi = self.box(state, time)
            return jnp.where(grad_value[2] > 0, lo, hi)[None], jnp.zeros(1)

        def partial_max_magnitudes(self, state, time, value, grad_value_box):
            lo, hi = self.box(state, time)
            return jnp.array([jnp.abs(jnp.cos(state[2])), jnp.abs(jnp.sin(state[2])),
                              jnp.maximum(jnp.abs(lo), jnp.abs(hi))])

    hg = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.asarray(grid.lo, jnp.float32), jnp.asarray(grid.hi, jnp.float32)), grid.shape,
        periodic_dims=2)
    np.testing.assert_allclose(np.asarray(hg.states), grid.states(np.float32), atol=1e-5)
    return TableLoop(), hg


def hj_tube_settings(accuracy, l0, form="vi"):
    """hj_reachability settings of the BRT: "vi" the variational inequality
    min{dV/dt + H, l - V} = 0 (V <- min(V, l) after every step), what verify() solves
    under a time-varying error; "restricted" hj's own ``backwards_reachable_tube``
    (min(H, 0)), the same tube only for a time-invariant Hamiltonian."""
    if form == "vi":
        l0 = jnp.asarray(l0)
        return hj.SolverSettings.with_accuracy(accuracy, value_postprocessor=lambda t, v: jnp.minimum(v, l0))
    return hj.SolverSettings.with_accuracy(accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)


def hj_solve(grid, cs, accuracy, form="vi"):
    dyn, hg = hj_table_loop(grid, cs)
    l0 = jax.vmap(failure)(hg.states.reshape(-1, 3)).reshape(grid.shape)
    ss = hj_tube_settings(accuracy, l0, form)
    return np.asarray(hj.solve(ss, dyn, hg, jnp.array([0.0, -T]), l0, progress_bar=False)[-1])


def _compare(ours, theirs):
    d = np.abs(ours - theirs)[np.abs(theirs) < 1.0]
    return np.quantile(d, 0.5), np.quantile(d, 0.99), d.max(), int(((ours <= 0) != (theirs <= 0)).sum())


def test_table_closed_loop_with_a_fixed_box_matches_hj_reachability():
    grid, ctrl, dyn, _, _ = problem()
    err = rc.BoxError([0.2, 0.2, 0.04])
    cs = rc.control_set(ctrl.with_bounds(range="exact"), err, grid, None, dynamics=dyn, progress=False)
    ver = rc.verify(dyn, ctrl, err, grid, failure, T, control_set=cs, accuracy="very_high", progress=False, outside="exit")
    # hj_reachability reads the one slice at every time
    both = rc.ControlSet(jnp.stack([cs.lo[0]] * 2), jnp.stack([cs.hi[0]] * 2), jnp.asarray([0.0, T]), True, "copy")
    # a time-invariant Hamiltonian: verify() solves the min(H, 0) form, as hj does
    assert ver.value.metadata["scheme"]["tube"].startswith("min(H, 0)")
    q50, q99, worst, masks = _compare(np.asarray(ver.value.values[-1]),
                                      hj_solve(grid, both, "very_high", form="restricted"))
    # same derivatives, flux and steps: float32 round-off over the ~150 steps
    assert q50 < 1e-4 and q99 < 1e-3 and worst < 5e-3
    assert masks <= 3


@pytest.mark.parametrize("accuracy", ["very_high", "low"])
def test_table_closed_loop_under_growing_error_matches_hj_reachability(accuracy):
    grid, ctrl, dyn, err, cs = problem()
    # the table really switches inside the error boxes: some nodes get the full range
    assert float(np.mean((np.asarray(cs.lo[-1]) < -0.9) & (np.asarray(cs.hi[-1]) > 0.9))) > 0.02
    ver = rc.verify(dyn, ctrl, err, grid, failure, T, control_set=cs, accuracy=accuracy, progress=False, outside="exit")
    assert ver.value.metadata["scheme"]["tube"].startswith("variational inequality")
    ours = np.asarray(ver.value.values[-1])
    q50, q99, worst, masks = _compare(ours, hj_solve(grid, cs, accuracy))
    # the boxes switch at the slice times and the two solvers place their steps differently
    # (each its own CFL bound), so they meet each switch a fraction of a step apart: O(dt)
    # differences where the switch matters, round-off elsewhere (with a fixed box above,
    # the same grid and scheme agree to 1e-4). Reading the boxes at time to go instead of
    # forward time gives a median of 0.03, a 99th percentile of 1.4-2 and ~1,000 flipped nodes.
    assert q50 < 3e-3 and q99 < 0.03 and worst < 0.1
    assert masks <= max(5, int(0.01 * (ours <= 0).sum()))
    # and the BRT is a real one: it grows well past the obstacle
    l_nodes = np.asarray(jax.vmap(failure)(jnp.asarray(grid.states(np.float32).reshape(-1, 3))))
    assert int((ours <= 0).sum()) > 1.5 * int((l_nodes <= 0).sum())


def test_restricted_tube_is_larger_under_growing_error():
    """hj's min(H, 0) tube lets the state wait for a larger error box: under growing error
    it holds clearly more nodes than the variational inequality verify() solves (the
    restricted form is the tube of the system allowed to stop, so it contains ours)."""
    grid, ctrl, dyn, err, cs = problem()
    ver = rc.verify(dyn, ctrl, err, grid, failure, T, control_set=cs, accuracy="low", progress=False, outside="exit")
    ours = np.asarray(ver.value.values[-1]) <= 0
    restricted = hj_solve(grid, cs, "low", form="restricted") <= 0
    assert int((ours & ~restricted).sum()) <= 5
    assert int(restricted.sum()) > int(ours.sum()) + 0.02 * int(ours.sum()), (restricted.sum(), ours.sum())
