"""consistency.inclusion_reach: V-steered trajectories of the solver's own model.

x' = u on a line, failure {x <= 0}: with U = [-1, 0.5] the inclusion's best trajectory
runs down at speed 1, so its lowest l from x0 > 0 is x0 - T, which is also V(x0)
(closed form); a V lowered by hand is caught as "not reached by the solver's model";
where the box's lower end flips from -1 to +1 across one cell, the interpolated model stops
halfway through the cell and the cell hull runs through it (cell_hull). The loop model: pieces
ending at the horizon, the box read at every RK4 stage (U = [-x, 2] gives x0 e^-T, which a held
box misses), the dynamics at forward time (a drift -t / 2, closed form).
"""

from dataclasses import replace

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore.cases.rover import consistency
from rovercore.bounds.control_set import ControlSet
from rovercore.controllers import TabulatedController
from rovercore.falsify import Falsification
from rovercore.value import ValueFunction

T = 2.0


def _f0(x, t):
    return jnp.zeros(1, x.dtype)


def _G(x, t):
    return jnp.ones((1, 1), x.dtype)


def _failure(x):
    return x[0]


def _verify(lo_fn, hi_fn):
    # The closed forms are of the unbounded line and the runs they check go down, towards
    # failure, never leaving the grid; so leaving the grid (the upper face x = 4, where
    # u = 0.5 flows out) is not counted as failure (outside="exit"): it would redirect the
    # V-steered runs to that face, away from the closed forms' paths.
    grid = rc.Grid([-2.5], [4.0], [261])  # wide enough below 0 that no run leaves it
    dyn = rc.ControlAffineDynamics(_f0, _G, [-1.0], [1.0])
    x = grid.axes[0]
    cs = ControlSet(jnp.asarray(lo_fn(x), jnp.float32)[None, :, None], jnp.asarray(hi_fn(x), jnp.float32)[None, :, None],
                    jnp.zeros(1), exact=True, method="given")
    ver = rc.verify(dyn, None, rc.BoxError([0.0]), grid, _failure, T, control_set=cs, progress=False,
                    outside="exit")
    return grid, ver


def test_inclusion_reaches_the_closed_form_minimum():
    grid, ver = _verify(lambda x: np.full_like(x, -1.0), lambda x: np.full_like(x, 0.5))
    x0 = np.linspace(0.3, 3.7, 35)[:, None]
    m = consistency.inclusion_reach(ver, x0, progress=False)
    np.testing.assert_allclose(m, x0[:, 0] - T, atol=1e-3)
    # and the PDE's V agrees with it (the solver's model and its value are consistent here)
    np.testing.assert_allclose(np.asarray(ver.at(x0)), x0[:, 0] - T, atol=0.03)


@pytest.mark.parametrize("dt", [0.01, 0.03])
def test_the_pieces_end_at_the_horizon(dt):
    # dt = 0.03 cuts T = 2 into 66 pieces of 0.03 and a last one of 0.02: the minimum is x0 - T,
    # not x0 - 67 dt = x0 - 2.01
    grid, ver = _verify(lambda x: np.full_like(x, -1.0), lambda x: np.full_like(x, 0.5))
    x0 = np.linspace(0.3, 2.3, 5)[:, None]
    np.testing.assert_allclose(consistency.inclusion_reach(ver, x0, dt=dt, progress=False), x0[:, 0] - T, atol=2e-4)
    p = consistency.inclusion_path(ver, x0[2], dt=dt)
    assert p["times"][-1] == T and len(p["times"]) == int(np.ceil(T / dt - 1e-9)) + 1
    np.testing.assert_allclose(p["states"][:, 0], x0[2, 0] - p["times"], atol=2e-4)


def test_the_box_is_read_at_every_stage():
    # U(x) = [-x, 2] on x > 0: the inclusion's lowest path is x' = -x, x(T) = x0 e^-T. Read once
    # per piece and held (a zero-order hold), it would be x0 (1 - dt)^(T / dt), 1 % lower.
    grid, ver = _verify(lambda x: -x, lambda x: np.maximum(2.0, -x + 1.0))
    x0 = np.array([[0.5], [1.5], [3.0]])
    m = consistency.inclusion_reach(ver, x0, progress=False)
    np.testing.assert_allclose(m, x0[:, 0] * np.exp(-T), rtol=2e-5)
    assert np.all(np.abs(m / (x0[:, 0] * 0.99 ** 200) - 1) > 5e-3)


def test_the_dynamics_see_the_forward_time():
    # x' = u - t / 2 (forward time t in s), U = [-1, 0.5]: the lowest path is x0 - T - T^2 / 4.
    # Read at t = 0 it would be x0 - T; read at the solver's time t - T, x0 - T + T^2 / 4.
    grid = rc.Grid([-2.5], [4.0], [261])
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.full(1, -0.5 * t, x.dtype), _G, [-1.0], [1.0])
    n = grid.shape[0]
    cs = ControlSet(jnp.full((1, n, 1), -1.0), jnp.full((1, n, 1), 0.5), jnp.zeros(1), exact=True, method="given")
    ver = rc.verify(dyn, None, rc.BoxError([0.0]), grid, _failure, T, control_set=cs, progress=False,
                    outside="exit")  # as _verify: the closed form is of the unbounded line
    x0 = np.array([[1.2], [2.0], [3.5]])
    m = consistency.inclusion_reach(ver, x0, progress=False)
    np.testing.assert_allclose(m, x0[:, 0] - T - T ** 2 / 4, atol=1e-4)


def test_a_box_that_forbids_descending_stops_the_inclusion():
    # above x = 1.5 the box is [0, 1]: nothing can move down, so l stays at x0 there
    grid, ver = _verify(lambda x: np.where(x < 1.5, -1.0, 0.0), lambda x: np.ones_like(x))
    x0 = np.array([[1.0], [2.0], [3.0]])
    m = consistency.inclusion_reach(ver, x0, progress=False)
    np.testing.assert_allclose(m, [1.0 - T, 2.0, 3.0], atol=1e-3)


def test_a_value_lower_than_its_model_is_attributed_to_the_solution():
    grid, ver = _verify(lambda x: np.full_like(x, -1.0), lambda x: np.full_like(x, 0.5))
    vf = ver.value
    low = replace(ver, value=ValueFunction(np.asarray(vf.values) - 1.0, vf.times, vf.grid, vf.metadata))
    x0 = np.linspace(0.25, 3.75, 15)[:, None]  # BRT of the lowered V: x0 < 3
    none = Falsification(x0, np.full(len(x0), np.inf, np.float32), np.zeros((0,)), "none")
    rep = consistency.gap_attribution(low, none, consistency.inclusion_reach(low, x0, progress=False))
    in_brt = x0[:, 0] < 3.0
    reach = x0[:, 0] < T
    assert rep["brt_not_falsified"] == in_brt.sum() == 11
    assert rep["reached_by_solver_model"] == (in_brt & reach).sum() == 7
    assert rep["not_reached_by_solver_model"] == (in_brt & ~reach).sum() == 4
    assert rep["solver_model_reaches_outside_brt"] == 0


def test_the_cell_hull_runs_through_a_cell_the_interpolated_boxes_stop_in():
    # U = [-1, 1] at the nodes x >= 0.5 and [1, 1] below (h = 0.025): interpolated, the lower
    # end is 0 at the cell's midpoint 0.4875, where descending stops; the hull of the cell
    # [0.475, 0.5] is [-1, 1] all through it, so the hull model reaches its lower node 0.475
    # (below it, U = [1, 1] pushes back: RK4 with the box read at every stage chatters
    # there, within one piece dt = 0.01 of it) and so enters the failure set x <= 0.48
    grid, ver = _verify(lambda x: np.where(x >= 0.5 - 1e-9, -1.0, 1.0), lambda x: np.ones_like(x))
    h = float(grid.spacing[0])
    assert abs(h - 0.025) < 1e-9
    x0 = np.array([[0.75], [1.0]])
    fail = lambda x: x[0] - 0.48
    interp = consistency.inclusion_reach(ver, x0, failure=fail, progress=False)
    hull = consistency.inclusion_reach(ver, x0, failure=fail, box="cell_hull", progress=False)
    np.testing.assert_allclose(interp, 0.4875 - 0.48, atol=1e-3)
    assert np.all(hull < 0) and np.all(np.abs(hull - (0.475 - 0.48)) <= 0.01)
    # attribution: both states lie in the BRT of V lowered by hand, neither is falsified
    vf = ver.value
    low = replace(ver, value=ValueFunction(np.asarray(vf.values) - 5.0, vf.times, vf.grid, vf.metadata))
    none = Falsification(x0, np.full(2, np.inf, np.float32), np.zeros((0,)), "none")
    rep = consistency.gap_attribution(low, none, interp, cell_hull_min_l=hull)
    assert rep["not_reached_by_solver_model"] == 2
    assert rep["cell_hull"]["reached_only_by_cell_hull"] == 2 and rep["cell_hull"]["not_reached_by_cell_hull"] == 0
    with pytest.raises(ValueError, match="cell_hull_min_l"):
        consistency.gap_attribution(low, none, interp, cell_hull_min_l=np.ones(3))


def test_the_cell_hull_path_uses_controls_the_table_cannot_produce_there():
    # a table that flips from +1 (nodes <= 0.475) to -1 (nodes >= 0.5), perfect estimation: the
    # closed loop x' = pi(x) stops where the interpolant is 0 (x = 0.4875). Its control set at
    # the nodes is the node value, so the cell-hull model descends through the cell with u = -1
    # where the real control is pi(x) = 1 - 80 (x - 0.475) in (-1, 1]: from 1.0 in steps of 0.01 it
    # uses u = -1 at x = 0.49 and 0.48 (outside by 0.8 and 1.6); from 0.48 its RK4 stages sit at
    # 0.48, 0.475, 0.475 (the cell above: u = -1) and 0.47 (the cell below, whose hull is [1, 1]:
    # u = +1), so its lowest point is 0.48 + dt / 6 (-1 - 2 - 2 + 1) = 0.48 - 0.02 / 3.
    # The interpolated boxes are pi itself (same grid, zero error): that path is realisable.
    grid = rc.Grid([-2.5], [4.0], [261])
    table = TabulatedController(grid, np.where(np.asarray(grid.axes[0]) >= 0.5 - 1e-9, -1.0, 1.0))
    dyn = rc.ControlAffineDynamics(_f0, _G, [-1.0], [1.0])
    fail = lambda x: x[0] - 0.48
    ver = rc.verify(dyn, table, rc.BoxError([0.0]), grid, fail, T, progress=False)
    x0 = np.array([1.0])
    hull = consistency.inclusion_path(ver, x0, controller=table, error=rc.BoxError([0.0]), box="cell_hull")
    interp = consistency.inclusion_path(ver, x0, controller=table, error=rc.BoxError([0.0]), box="interpolated")
    assert hull["min_l"] < 0 < interp["min_l"] < 0.0075 + 1e-3
    # descending at speed 1 from 1.0, the hull path enters the cell (0.475, 0.5) after 0.5 s
    first = int(np.argmax(hull["outside"]))
    assert hull["outside_steps"] == 2 and first == 51
    x = hull["states"][:-1, 0]
    in_cell = (x > 0.475) & (x < 0.5)
    np.testing.assert_allclose(hull["range_lo"][in_cell, 0], 1 - 80 * (x[in_cell] - 0.475), atol=1e-3)
    assert hull["max_excess"] == pytest.approx(1.6, abs=1e-3)
    assert hull["steps_to_min"] == 53 and hull["min_l"] == pytest.approx(-0.02 / 3, abs=1e-4)
    np.testing.assert_allclose(hull["range_lo"], hull["range_hi"])  # zero error: a single control
    assert interp["outside_steps"] == 0 and interp["max_excess"] < 1e-3
    assert hull["states"].shape == (201, 1) and hull["u"].shape == (200, 1) and hull["l"].shape == (201,)
    with pytest.raises(ValueError, match="TabulatedController"):
        consistency.inclusion_path(ver, x0, controller=rc.AnalyticController(lambda xh: -xh), error=rc.BoxError([0.0]))
    with pytest.raises(ValueError, match="both the controller"):
        consistency.inclusion_path(ver, x0, controller=table)
    with pytest.raises(ValueError, match=r"shape \(1,\)"):
        consistency.inclusion_path(ver, np.ones(2))


def test_the_path_is_checked_against_the_box_the_control_set_holds_at_that_time():
    # pi = -x / 2, error growing as 0.2 t, control-set slices every 0.5 s: at a step in
    # [t_k, t_k+1) the solve reads the slices k and k + 1, whose union is the later box 0.2 t_k+1,
    # so the range the path is checked against is -(x -+ 0.2 t_k+1) / 2
    grid = rc.Grid([-2.5], [4.0], [261])
    tg = rc.Grid([-3.0], [4.5], [301])  # the same nodes, 0.5 beyond the largest box (0.4)
    table = TabulatedController(tg, -0.5 * np.asarray(tg.axes[0]))
    dyn = rc.ControlAffineDynamics(_f0, _G, [-1.0], [1.0])
    err = rc.GrowingBoxError([0.2])
    ver = rc.verify(dyn, table, err, grid, _failure, T, control_set_times=np.linspace(0.0, T, 5), progress=False)
    p = consistency.inclusion_path(ver, np.array([1.0]), controller=table, error=err, box="interpolated")
    t_next = (np.floor(p["times"][:-1] / 0.5 + 1e-6) + 1) * 0.5
    x = p["states"][:-1, 0]
    np.testing.assert_allclose(p["range_lo"][:, 0], -0.5 * (x + 0.2 * t_next), atol=2e-3)
    np.testing.assert_allclose(p["range_hi"][:, 0], -0.5 * (x - 0.2 * t_next), atol=2e-3)
    # the interpolated boxes of a linear table are that range itself: nothing lies outside
    assert p["outside_steps"] == 0


def test_refusals():
    grid, ver = _verify(lambda x: np.full_like(x, -1.0), lambda x: np.full_like(x, 0.5))
    with pytest.raises(ValueError, match="control set"):
        consistency.inclusion_reach(replace(ver, control_set=None), np.ones((2, 1)), progress=False)
    with pytest.raises(ValueError, match="dynamics"):
        consistency.inclusion_reach(replace(ver, problem={}), np.ones((2, 1)), failure=_failure, progress=False)
    with pytest.raises(ValueError, match="box must be"):
        consistency.inclusion_reach(ver, np.ones((2, 1)), box="nearest", progress=False)
    with pytest.raises(ValueError, match=r"shape \(B, 1\)"):
        consistency.inclusion_reach(ver, np.ones((2, 3)), progress=False)
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        consistency.inclusion_reach(ver, np.ones((2, 1)), dt=0.0, progress=False)
    none = Falsification(np.ones((2, 1)), np.ones(2), np.zeros((0,)), "none")
    with pytest.raises(ValueError, match="one per state"):
        consistency.gap_attribution(ver, none, np.ones(3))
