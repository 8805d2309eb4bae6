"""Leaving the grid: verify(outside="failure") (default) against the true, unbounded loop,
and outside="exit" (the extrapolated boundary, the old answer)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

import rovercore as rc
from rovercore import falsify
from rovercore.bounds.control_set import ControlSet
from rovercore.value import node_gradient
from rovercore.verification import outside_failure


def drift_loop():
    """x' = 1 + u, u = 0.2 tanh(x_hat) in [-0.2, 0.2], |e| <= 0.5: the loop always moves right,
    the adversary fastest with e = +0.5 (u = 0.2 tanh(x + 0.5), increasing in e)."""
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.ones(1), lambda x, t: jnp.eye(1), [-0.2], [0.2])
    law = rc.AnalyticController(lambda xh: 0.2 * jnp.tanh(xh), monotone=True, name="0.2 tanh(x_hat)")
    return dyn, law, rc.BoxError([0.5])


def reach_edge(target, T):
    """The x0 whose fastest trajectory reaches ``target`` exactly at T (closed loop ODE)."""
    end = lambda x0: solve_ivp(lambda t, y: 1 + 0.2 * np.tanh(y + 0.5), (0, T), [x0], rtol=1e-11,
                               atol=1e-12).y[0, -1] - target
    return brentq(end, target - 3.0, target)


def margin_of(ver, states):
    """soundness_report's local margin: one cell diagonal x |grad V| at the states."""
    vf = ver.value
    g = np.asarray(vf.grid.interpolate(node_gradient(vf.grid, np.asarray(vf._slice(-ver.horizon))), states,
                                       out_of_bounds="nan"))
    m = math.hypot(*vf.grid.spacing) * np.linalg.norm(g, axis=-1)
    return np.where(np.isfinite(m), m, 0.0)


@pytest.fixture(scope="module")
def drift_solves():
    """(grid, default verification, "exit" verification) of the drift loop with failure
    x >= 2.3, beyond the grid [-2, 2], T = 1 s."""
    dyn, law, err = drift_loop()
    g = rc.Grid([-2.0], [2.0], [81])
    fail = lambda x: 2.3 - x[0]
    return (g, rc.verify(dyn, law, err, g, fail, 1.0, progress=False),
            rc.verify(dyn, law, err, g, fail, 1.0, progress=False, outside="exit"))


def test_truncation_closed_form_failure_and_exit(drift_solves):
    """Failure at x >= 2.3, beyond the grid [-2, 2]: the true BRT is {x0 >= reach_edge(2.3)};
    the default adds the states that reach the right face (x0 >= reach_edge(2)): a superset,
    tight to the closed form; "exit" keeps the old answer (nothing on the grid reaches l <= 0
    inside it, so nothing is in its BRT), which misses truly unsafe states."""
    g, ver, old = drift_solves
    T = 1.0
    x, dx = g.axes[0], g.spacing[0]
    edge_face, edge_true = reach_edge(2.0, T), reach_edge(2.3, T)
    brt = ver.brt()
    assert ver.description["outside"]["rule"] == "failure" and ver.description["outside"]["marked_nodes"] == 1
    assert "leaving the grid counts as failure" in ver.description["answer"]
    # sound side: every node 2 cells past the edge is in; tight: none 3 cells short of it (the
    # jump from the outside's -max l to the safe side's small l is smeared towards unsafe,
    # by 2.2 cells here and 2.4 on a grid twice as fine: an O(dx) error)
    assert brt[x >= edge_face + 2 * dx].all() and not brt[x <= edge_face - 3 * dx].any()
    # the old answer: the extrapolated boundary sees no failure, true failures included
    assert old.description["outside"] == {"rule": "exit", "note": old.description["outside"]["note"],
                                          "marked_nodes": 0}
    assert not old.brt().any()
    assert (x >= edge_true + 2 * dx).sum() >= 5  # truly unsafe nodes "exit" calls safe


def test_unbounded_falsifier_breaks_no_default_safe_state(drift_solves):
    """The falsifier on the true (unbounded) loop with the true failure x >= 2.3: no confirmed
    witness from a state the default calls safe; from the states "exit" calls safe it finds
    some (the negative control)."""
    dyn, law, err = drift_loop()
    _, ver, old = drift_solves
    fail = lambda x: 2.3 - x[0]
    states = np.linspace(-1.9, 1.95, 40)[:, None].astype(np.float32)
    ad = falsify.adversarial(dyn, law, err, fail, states, 1.0, dt=0.05, starts=2, iterations=20, progress=False)
    assert falsify.soundness_report(ver, ad)["falsified_outside_brt"] == 0
    assert falsify.soundness_report(old, ad)["falsified_outside_brt"] > 0
    assert ad.falsified.sum() > 0


def test_inward_flow_marks_nothing_and_changes_nothing():
    """A stable loop (x' = -x + 0.3 u, y' = -y, the flow points inward at every face): no node
    is marked and the values equal the "exit" solve's exactly."""
    dyn = rc.ControlAffineDynamics(lambda x, t: -x, lambda x, t: jnp.array([[0.3], [0.0]]), [-1.0], [1.0])
    law = rc.AnalyticController(lambda xh: jnp.tanh(xh[0] - xh[1]), monotone=True, name="tanh(x - y)")
    g = rc.Grid([-2.0, -2.0], [2.0, 2.0], [17, 17])
    fail = lambda x: jnp.hypot(x[0] - 0.5, x[1]) - 0.4
    a = rc.verify(dyn, law, rc.BoxError([0.3, 0.3]), g, fail, 0.5, progress=False, accuracy="low")
    b = rc.verify(dyn, law, rc.BoxError([0.3, 0.3]), g, fail, 0.5, progress=False, accuracy="low",
                  outside="exit")
    assert a.description["outside"]["marked_nodes"] == 0
    assert a.brt().any() and not a.brt().all()
    np.testing.assert_array_equal(np.asarray(a.value.values), np.asarray(b.value.values))
    assert a.exact and b.exact


def test_marking_dilates_one_node_along_the_face_and_follows_the_controls():
    """Outflow through the top face (y = hi) only at the node x = 0: that node and its two
    neighbours along the face are marked, nothing else (the bottom face sees the same flow
    inward, the x faces none). With the actuator limits u in [-1, 1] and G = e_y the whole
    top and bottom faces can flow out; a control set whose boxes keep u = 0 at the bottom
    marks only the top."""
    g = rc.Grid([-1.0, 0.0], [1.0, 1.0], [11, 6])
    bump = lambda x, t: jnp.array([0.0, jnp.maximum(0.05 - jnp.abs(x[0]), 0.0)])
    dyn0 = rc.ControlAffineDynamics(bump, lambda x, t: jnp.zeros((2, 1)), [-1.0], [1.0])
    l = np.ones(g.shape)
    l_aug, fb = outside_failure(dyn0, g, l, [0.0])
    marked = np.asarray(fb.mask)
    expect = np.zeros(g.shape, bool)
    expect[4:7, -1] = True
    np.testing.assert_array_equal(marked, expect)
    assert np.all(np.asarray(l_aug)[marked] < 0) and np.all(np.asarray(l_aug)[~marked] == 1.0)

    dyn1 = rc.ControlAffineDynamics(lambda x, t: jnp.zeros(2), lambda x, t: jnp.array([[0.0], [1.0]]), [-1.0],
                                    [1.0])
    _, fb = outside_failure(dyn1, g, l, [0.0])
    m = np.asarray(fb.mask)
    assert m[:, 0].all() and m[:, -1].all() and not m[:, 1:-1].any()

    lo = np.zeros((2,) + g.shape + (1,), np.float32)
    hi = np.zeros_like(lo)
    hi[1, :, -1] = 0.5  # u > 0 possible at the top face in the second slice only
    cs = ControlSet(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray([0.0, 0.5]))
    _, fb = outside_failure(dyn1, g, l, [0.0], control_set=cs)
    m = np.asarray(fb.mask)
    assert m[:, -1].all() and not m[:, :-1].any()


def test_time_varying_outflow_sampled_and_labelled_conservative():
    """Outflow through the right face only in the second half of the horizon (x' = 1 for
    t >= 0.5, else 0): found at the solve's saved times, only that face is marked (the left
    face never sees an outward flow), and the label is conservative (the node is failure
    for the whole horizon). The BRT: x0 >= 0.5 leaves by T = 1 s, x0 = 0.2 ends at 0.7."""
    law = rc.AnalyticController(lambda xh: 0.0 * xh[0], monotone=True, name="0")
    g = rc.Grid([-1.0], [1.0], [41])
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.where(t >= 0.5, 1.0, 0.0) * jnp.ones(1),
                                   lambda x, t: jnp.eye(1), [-0.1], [0.1])
    ver = rc.verify(dyn, law, rc.BoxError([0.1]), g, lambda x: 5.0 - x[0], 1.0, progress=False, accuracy="low")
    rec = ver.description["outside"]
    assert rec["marked_nodes"] == 1 and rec["conservative_in_time"] and not ver.exact
    assert "conservative" in ver.description["answer"]
    x = g.axes[0]
    assert ver.brt()[x >= 0.6].all() and not ver.brt()[x <= 0.3].any()
    # sampled only at t = 0 (before the drift starts) the outflow is missed: what the sampling assumes
    zero = ControlSet(jnp.zeros((1,) + g.shape + (1,)), jnp.zeros((1,) + g.shape + (1,)), jnp.asarray([0.0]))
    _, fb = outside_failure(dyn, g, np.ones(g.shape), [0.0, 0.25], control_set=zero)
    assert not np.asarray(fb.mask).any()
    _, fb = outside_failure(dyn, g, np.ones(g.shape), [0.0, 0.75], control_set=zero)
    assert np.asarray(fb.mask)[-1] and np.asarray(fb.mask).sum() == 1


@pytest.mark.slow
def test_quantitative_value_is_a_lower_bound_of_the_true_min_l():
    """2-D double integrator x' = y, y' = u, u = clip(-x_hat - 1.5 y_hat, +-1), on [-2, 2] x
    [-1, 1] (the velocity can leave the grid), T = 1.5 s: for every sampled state, the replayed min l of
    the falsifiers' worst witness on the true unbounded loop is >= V(x) - margin (V is a
    lower bound of the true value, the exit being failure)."""
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.array([x[1], 0.0]), lambda x, t: jnp.array([[0.0], [1.0]]),
                                   [-1.0], [1.0])
    law = rc.AnalyticController(lambda xh: -xh[0] - 1.5 * xh[1], monotone=True, name="-x - 1.5 y")
    err = rc.BoxError([0.4, 0.2])
    g = rc.Grid([-2.0, -1.0], [2.0, 1.0], [25, 17])
    fail = lambda x: 1.6 - jnp.abs(x[0])
    T = 1.5
    ver = rc.verify(dyn, law, err, g, fail, T, progress=False, accuracy="low")
    assert ver.description["outside"]["marked_nodes"] > 0
    rng = np.random.default_rng(3)
    states = np.stack([rng.uniform(-1.9, 1.9, 32), rng.uniform(-0.95, 0.95, 32)], 1).astype(np.float32)
    ad = falsify.adversarial(dyn, law, err, fail, states, T, dt=0.1, starts=1, iterations=20,
                             stop_when_falsified=False, progress=False)
    rep = falsify.replay(dyn, law, err, fail, states, ad.errors, dt=0.1, horizon=T)
    v = np.asarray(ver.at(states))
    margin = margin_of(ver, states) + rep.error_estimate + 1e-4
    assert rep.admissible.all()
    assert np.all(rep.min_l >= v - margin), (rep.min_l - v + margin).min()
    # the check is not vacuous: some states are safe, some witnesses come close to V
    assert (v > 0).any() and (v <= 0).any()


@pytest.mark.slow
def test_taxiing_reproduction_design_grid():
    """The taxiing quick design grid (41 x 41 on [-11, 11] m x [-0.49, 0.49] rad), gains
    (-0.06, -0.44), the design bound: the worst case turns past the grid's heading range.
    Under the default no replay-confirmed falsified state lies outside the BRT; under "exit"
    some do (the unsound old answer)."""
    from dataclasses import replace

    from rovercore.cases import taxinet as tx

    cfg = tx.quick(tx.TaxiNetConfig(progress=False))
    c = replace(cfg, gains=(-0.06, -0.44), grid=cfg.design_grid)
    dyn, ctrl, grid, _, x0 = tx.problem(c)
    eb = tx.error_box(c, 2, (4.93, 0.179))
    ver = rc.verify(dyn, ctrl, eb, grid, tx.failure_fn(c), c.horizon, accuracy=c.accuracy, progress=False)
    old = rc.verify(dyn, ctrl, eb, grid, tx.failure_fn(c), c.horizon, accuracy=c.accuracy, progress=False,
                    outside="exit")
    rng = np.random.default_rng(0)
    st = np.stack([rng.uniform(-9.5, 9.5, 300), rng.uniform(-0.45, 0.45, 300)], 1).astype(np.float32)
    sel = st[np.asarray(old.at(st)) > 0][:80]
    ad = falsify.adversarial(dyn, ctrl, eb, tx.failure_fn(c), sel, c.horizon, dt=0.02, progress=False)
    assert falsify.soundness_report(ver, ad)["falsified_outside_brt"] == 0
    assert falsify.soundness_report(old, ad)["falsified_outside_brt"] > 0
    assert ver.description["outside"]["marked_nodes"] > 0 and float(ver.at(x0)) <= 0 < float(old.at(x0))
