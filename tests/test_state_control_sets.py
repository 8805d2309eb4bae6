"""Per-node control sets of state-dependent error bounds (bounds.state_sets, control_set, verify).

A closed form on the scalar loop x' = clip(-k x_hat) with ebar(x) = a + b |x|; the node boxes
and the control boxes of every controller kind against dense sampling of the neighbourhoods;
provenance that tells two bounds with one global sup apart; the refusals."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore.bounds.control_set import check_provenance, control_set
from rovercore.bounds.range import interval_range_bounds
from rovercore.bounds.state_sets import STATE_LEVELS, node_boxes, node_neighbourhoods, quantise_up
from rovercore.sampled_data import SampledDataError
from rovercore.state_error import GridError, RegionError, StateDependentError


# ------------------------------------------------------------------ closed form
def _edge(a, b, k, U, c, T):
    """The BRT edge x_B of x' = clip(-k x_hat, -U, U), x_hat = x + e, |e| <= a + b |x|, failure
    |x| >= c over the horizon T: the unsafe states are |x0| >= x_B.

    For 0 <= x <= c the error that pushes outward is e = -(a + b x), so the fastest outward
    speed is v(x) = min(U, alpha - gamma x), alpha = k a, gamma = k (1 - b) (0 < b < 1; v > 0 on
    [0, c] needs alpha > gamma c). Clipped for x < x_s = (alpha - U) / gamma: there x moves at U.
    The time from x0 to c is tau(x0) = ln((alpha - gamma x0) / (alpha - gamma c)) / gamma for
    x0 >= x_s, and (x_s - x0) / U + tau(x_s) below; x_B solves tau(x_B) = T (0 if tau(0) <= T).
    By symmetry the same holds for x < 0."""
    alpha, gamma = k * a, k * (1.0 - b)
    assert 0 < b < 1 and alpha > gamma * c
    x_s = max((alpha - U) / gamma, 0.0)
    tau_s = np.log((alpha - gamma * x_s) / (alpha - gamma * c)) / gamma
    if T <= tau_s:
        return (alpha - (alpha - gamma * c) * np.exp(gamma * T)) / gamma
    return max(x_s - U * (T - tau_s), 0.0)


def test_closed_form_edge_against_an_ode_solve():
    """The edge formula is the fastest outward flow: integrate it from x_B for T and land on c."""
    from scipy.integrate import solve_ivp

    a, b, k, U, c = 0.5, 0.5, 1.0, 0.4, 0.5
    for T in (0.5, 1.0, 1.2):
        xb = _edge(a, b, k, U, c, T)
        sol = solve_ivp(lambda t, x: [min(U, k * (a + b * abs(x[0]) - x[0]))], (0, T), [xb], rtol=1e-10,
                        atol=1e-12)
        assert abs(sol.y[0, -1] - c) < 1e-6, (T, xb, sol.y[0, -1])


def _scalar_problem(n=201, L=1.0, U=0.4, k=1.0):
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-U], [U])
    ctrl = rc.AnalyticController(lambda xh: -k * xh, monotone=True)
    return dyn, ctrl, rc.Grid([-L], [L], [n])


def _scalar_table(g, k, margin):
    """-k x_hat tabulated on the nodes of g extended by ``margin`` nodes each side (same spacing),
    its range the interpolant's exact range over each box (which has no per-node method: the
    level boxes go through range_bounds)."""
    dx = g.spacing[0]
    tg = rc.Grid([g.lo[0] - margin * dx], [g.hi[0] + margin * dx], [g.shape[0] + 2 * margin])
    return rc.TabulatedController(tg, -k * tg.axes[0]).with_bounds(range="exact")


@pytest.mark.parametrize("kind, law", [("function", "analytic"), ("grid", "analytic"), ("grid", "table")])
def test_verify_brt_contains_the_closed_form_and_is_tighter_than_the_global_box(kind, law):
    """verify()'s BRT holds every state of the closed-form BRT (the method is conservative: no
    slack on the unsafe side), lies inside the closed form for the inflated bound it documents
    (one more spacing of |x| for the neighbourhood; for the table's level boxes also one
    rounding step; plus one node of the grid's numerical error), and is strictly smaller than
    the BRT of the global box (the sup over the grid)."""
    a, b, k, U, c, T = 0.5, 0.5, 1.0, 0.4, 0.5, 1.0
    dyn, ctrl, g = _scalar_problem(U=U, k=k)
    x, dx = g.axes[0], g.spacing[0]
    if law == "table":
        ctrl = _scalar_table(g, k, 110)  # the table covers the grid plus the global box (1.0)
    if kind == "function":
        err = StateDependentError(lambda s, t: a + b * jnp.abs(s), [-1.0], [1.0])
    else:  # a + b|x| is piecewise linear with its kink on a node: the grid's interpolant is exact
        err = GridError(g, (a + b * np.abs(x))[:, None])
    failure = lambda s: c - jnp.abs(s[0])
    ver = rc.verify(dyn, ctrl, err, g, failure, T, progress=False)
    method = ver.description["method"]
    assert not ver.exact and "state-dependent" in method and "conservative" in ver.description["answer"]
    assert ("own box" in method) == (law == "analytic") and ("rounded up" in method) == (law == "table")
    assert ver.control_set is not None and ver.control_set.lo.shape == (1, len(x), 1)
    unsafe = ver.brt()
    xb = _edge(a, b, k, U, c, T)
    assert 0.05 < xb < c
    truth = np.abs(x) >= xb
    assert np.all(unsafe[truth]), x[truth & ~unsafe]
    extra = b * dx
    if law == "table":  # verify()'s default levels
        q = quantise_up(node_boxes(err, g, [0.0]), STATE_LEVELS)
        extra += float(np.max(np.diff(q.levels[0])))
    outer = _edge(a + extra, b, k, U, c, T)
    assert np.all(np.abs(x[unsafe]) >= outer - dx - 1e-6), (outer, np.abs(x[unsafe]).min())
    glob = rc.verify(dyn, ctrl, rc.BoxError([a + b * 1.0]), g, failure, T, progress=False).brt()
    assert np.all(glob[unsafe]) and glob.sum() > unsafe.sum()
    if law == "table":  # finer levels: a BRT between the closed form and the default's
        cs = control_set(ctrl, err, g, dynamics=dyn, levels=24)
        fine = rc.verify(dyn, ctrl, err, g, failure, T, progress=False, control_set=cs).brt()
        assert np.all(fine[truth]) and np.all(unsafe[fine])


def test_max_safe_scale_of_a_state_dependent_bound_against_the_closed_form():
    """The largest scale s of ebar = s (a + b|x|) with x0 safe: the closed form's s* solves
    x_B(s a, s b) = x0. The answer is conservative (at most s*, up to the bisection's tolerance)
    and no smaller than the s that puts the documented inflated bound's edge (one more
    spacing of |x|, one more node of numerical error) on x0."""
    from scipy.optimize import brentq

    a, b, k, U, c, T, x0 = 0.5, 0.5, 1.0, 0.4, 0.5, 1.0, 0.3
    dyn, ctrl, g = _scalar_problem(U=U, k=k)
    dx = g.spacing[0]
    err = StateDependentError(lambda s, t: a + b * jnp.abs(s), [-1.0], [1.0])
    res = rc.max_safe_scale(dyn, ctrl, err, g, lambda s: c - jnp.abs(s[0]), T, [x0], tol=1e-3)
    s_true = brentq(lambda s: _edge(s * a, s * b, k, U, c, T) - x0, 0.7, 1.5)
    s_low = brentq(lambda s: _edge(s * (a + b * dx), s * b, k, U, c, T) - (x0 + dx), 0.7, 1.5)
    assert s_low - 2e-3 <= res["scale"] <= s_true + 2e-3, (s_low, res, s_true)


# ------------------------------------------------------------ containment
GRID = rc.Grid([-1.0, -np.pi], [1.0, np.pi], [9, 10], periodic_dims=1)


def _bounds():
    g = GRID
    return {
        "function": StateDependentError(lambda s, t: jnp.array([0.04 + 0.1 * jnp.abs(s[0]),
                                                                0.05 + 0.1 * jnp.sin(s[1]) ** 2]),
                                        [-1.0, -np.pi], [1.0, np.pi]),
        "grid": GridError(g, np.random.default_rng(3).uniform(0.0, 0.15, g.shape + (2,))),
        "regions": RegionError([0], [[-0.3, 0.2]], [[0.12, 0.05], [0.03, 0.02], [0.08, 0.1]]),
    }


def _wrap(g, x):
    x = np.array(x, float)
    for i in g.periodic_dims:
        P = g.hi[i] - g.lo[i]
        x[..., i] = g.lo[i] + np.mod(x[..., i] - g.lo[i], P)
    return x


_AT = {}


def _dense_ebar(err, g, xs, t=0.0):
    """ebar at states xs (k, n) and time t, periodic axes wrapped into the grid's period."""
    if id(err) not in _AT:  # one compiled program per bound (keyed while the bound lives)
        _AT[id(err)] = (err, jax.jit(jax.vmap(lambda s, tt: err.at(s, tt), in_axes=(0, None))))
    f = _AT[id(err)][1]
    return np.asarray(f(jnp.asarray(_wrap(g, xs), jnp.float32), jnp.float32(t)), float)


@pytest.mark.parametrize("name", ["function", "grid", "regions"])
def test_node_boxes_hold_ebar_over_every_neighbourhood(name):
    """node_boxes >= ebar at dense samples of each node's neighbourhood (x +- spacing, cut at the
    bounded faces, wrapped on the periodic axis), and the quantised level boxes >= node boxes."""
    err, g = _bounds()[name], GRID
    nb = node_boxes(err, g, [0.0])
    assert nb.shape == (1,) + g.shape + (2,)
    lo, hi = node_neighbourhoods(g)
    assert np.all(lo[0, :, 0] == -1.0) and np.all(hi[-1, :, 0] == 1.0)  # cut at the bounded faces
    assert np.allclose(lo[:, 0, 1], -np.pi - g.spacing[1])  # not cut on the periodic axis
    rng = np.random.default_rng(0)
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            u = np.concatenate([[[0, 0], [0, 1], [1, 0], [1, 1], [0.5, 0.5]], rng.uniform(0, 1, (60, 2))])
            xs = lo[i, j] + u * (hi[i, j] - lo[i, j])
            vals = _dense_ebar(err, g, xs)
            assert np.all(vals <= nb[0, i, j] * (1 + 1e-5) + 1e-6), (name, i, j, vals.max(0), nb[0, i, j])
    q = quantise_up(nb, levels=4)
    assert np.all(q.boxes[q.index] >= nb)
    assert q.count <= 16 and all(len(v) <= 4 for v in q.levels)


def test_grid_error_on_the_verification_grid_takes_the_max_filter_with_sup_box_s_answer():
    """The max-filter shortcut (a GridError on the grid itself) equals the generic path, which
    asks the bound's sup_box over each neighbourhood (split at the periodic seam)."""
    from rovercore.bounds.state_sets import _sup_over, _wrapped_pieces

    g = GRID
    err = GridError(g, np.random.default_rng(8).uniform(0, 1, (3,) + g.shape + (2,)), times=[0.0, 1.0, 2.0])
    fast = node_boxes(err, g, [0.0, 0.5, 2.0])
    lo, hi = node_neighbourhoods(g)
    plo, phi, owner = _wrapped_pieces(g, lo.reshape(-1, 2), hi.reshape(-1, 2))
    for k, (t0, t1) in enumerate([(0.0, 0.5), (0.5, 2.0)]):
        ref = np.zeros((int(np.prod(g.shape)), 2))
        np.maximum.at(ref, owner, _sup_over(err, plo, phi, t0, t1))
        assert np.allclose(fast[k].reshape(-1, 2), ref, rtol=1e-6), k


def test_time_varying_node_boxes_hold_every_instant_of_their_interval():
    err = StateDependentError(lambda s, t: jnp.array([0.05 + 0.1 * t * jnp.abs(s[0]), 0.02 + 0.01 * t]),
                              [-1.0, -np.pi], [1.0, np.pi])
    g, times = GRID, np.array([0.0, 0.5, 1.5])
    nb = node_boxes(err, g, times)
    assert nb.shape == (3,) + g.shape + (2,)
    assert np.array_equal(nb[2], nb[1])  # the last slice repeats the last interval's
    lo, hi = node_neighbourhoods(g)
    rng = np.random.default_rng(1)
    for k in range(2):
        for (i, j) in [(0, 0), (4, 5), (8, 9)]:
            xs = lo[i, j] + rng.uniform(0, 1, (40, 2)) * (hi[i, j] - lo[i, j])
            for t in np.linspace(times[k], times[k + 1], 5):
                assert np.all(_dense_ebar(err, g, xs, t) <= nb[k, i, j] + 1e-6)
    assert np.all(nb[1] > nb[0])  # grows with t: the later interval has the larger box


def _table():
    tg = rc.Grid([-1.6, -np.pi], [1.6, np.pi], [17, 12], periodic_dims=1)
    vals = np.random.default_rng(4).uniform(-1, 1, tg.shape)
    return rc.TabulatedController(tg, vals)


def _mlp():
    rng = np.random.default_rng(5)
    W1, b1 = rng.normal(size=(6, 3)).astype(np.float32), rng.normal(size=6).astype(np.float32)
    W2, b2 = 0.3 * rng.normal(size=(1, 6)).astype(np.float32), 0.1 * rng.normal(size=1).astype(np.float32)
    return rc.MLPController([(W1, b1), (W2, b2)], ("tanh", "identity"), 2, (1,))


class OwnRange(rc.Controller):
    """A user's controller with its own range_bounds (the interval inclusion): no per-node method,
    so control_set rounds the node boxes up to levels and calls it per level box."""

    name = "own"

    def one(self, xh):
        return jnp.array([jnp.tanh(2 * xh[0]) - 0.3 * jnp.sin(xh[1])])

    def describe(self):
        return {"type": "OwnRange"}

    def range_bounds(self, grid, ebars, u_lo, u_hi, *, progress=True, parallel=None):
        rb = interval_range_bounds(self.one, grid, ebars, u_lo, u_hi)
        return rc.RangeBounds(rb.lo, rb.hi, exact=False, method="own")


CONTROLLERS = {
    "own": OwnRange,
    "monotone": lambda: rc.AnalyticController(lambda xh: jnp.array([-1.2 * xh[0] + 0.3 * xh[1]]), monotone=True),
    "interval": lambda: rc.AnalyticController(lambda xh: jnp.array([jnp.sin(2 * xh[0]) * jnp.cos(xh[1]) + xh[0] ** 2])),
    "table": _table,
    "mlp": _mlp,
}


@pytest.mark.parametrize("kind, name", [("monotone", "regions"), ("interval", "function"), ("table", "function"),
                                        ("table", "regions"), ("mlp", "regions"), ("own", "function")])
def test_control_boxes_hold_the_law_under_every_neighbour_s_error(kind, name):
    """U(x) holds clip(pi(x + e)) for every |e| <= ebar(x'), x' anywhere in x's neighbourhood:
    dense samples of x' and of e (corners and interior) at every node."""
    err, g = _bounds()[name], GRID
    ctrl = CONTROLLERS[kind]()
    dyn = rc.ControlAffineDynamics(lambda s, t: 0.0 * s, lambda s, t: jnp.array([[1.0], [0.0]]), [-1.5], [1.5])
    cs = control_set(ctrl, err, g, dynamics=dyn, progress=False, levels=4)
    assert not cs.exact and "state-dependent" in cs.method
    per_node = kind != "own"  # per-node methods: each node's own box
    assert ("own box" in cs.method) == per_node and ("4 levels" in cs.method) == (not per_node), cs.method
    lo, hi = np.asarray(cs.lo[0]), np.asarray(cs.hi[0])
    nlo, nhi = node_neighbourhoods(g)
    law = jax.jit(jax.vmap(lambda s: jnp.clip(jnp.atleast_1d(ctrl.one(s)), -1.5, 1.5)))
    rng = np.random.default_rng(2)
    signs = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1], [0, 0]], float)
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            node = np.array([g.axes[0][i], g.axes[1][j]])
            xs = nlo[i, j] + rng.uniform(0, 1, (24, 2)) * (nhi[i, j] - nlo[i, j])
            eb = _dense_ebar(err, g, xs)  # (24, 2)
            es = np.concatenate([eb[:, None] * signs[None], eb[:, None] * rng.uniform(-1, 1, (24, 6, 2))], 1)
            u = np.asarray(law(jnp.asarray((node + es.reshape(-1, 2)), jnp.float32)))
            tol = 1e-5 * (1 + np.abs(u))
            assert np.all(u >= lo[i, j] - tol) and np.all(u <= hi[i, j] + tol), (kind, name, i, j)
    # per node, not global: inside the global box's set, and strictly inside somewhere for the
    # analytic laws (tables and networks resolve boxes by whole cells, which these small boxes share)
    glob = control_set(ctrl, rc.BoxError(rc.perception.error_sup(err, 0.0, 0.0, 2)), g, dynamics=dyn,
                       progress=False)
    assert np.all(np.asarray(glob.lo) <= lo[None] + 1e-5) and np.all(np.asarray(glob.hi) >= hi[None] - 1e-5)
    if kind in ("monotone", "interval"):
        assert np.any((np.asarray(glob.hi) - np.asarray(glob.lo))[0] > hi - lo + 1e-4)


def test_table_windows_per_node_are_the_touched_cells_of_each_node_s_box():
    """touched_node_bounds against the definition, node by node: min/max of the table over the
    nodes floor((x - e - lo) / dx) .. ceil((x + e - lo) / dx) per axis (wrapped on the periodic
    one), each node with its own random box, some covering the whole period."""
    from rovercore.bounds.table import touched_node_bounds

    ctrl, g = _table(), GRID
    tg, tab = ctrl.grid, np.asarray(ctrl.table)
    rng = np.random.default_rng(7)
    boxes = np.stack([rng.uniform(0, 0.55, g.shape), rng.uniform(0, 1.2, g.shape)], -1)
    boxes[0, 0, 1] = 3.5  # wider than the period
    rb = touched_node_bounds(ctrl, g, boxes[None], -np.inf * np.ones(1), np.inf * np.ones(1))
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            x, e = np.array([g.axes[0][i], g.axes[1][j]]), boxes[i, j]
            idx = []
            for k in range(2):
                a = int(np.floor((x[k] - e[k] - tg.lo[k]) / tg.spacing[k] + 1e-6))
                b = max(int(np.ceil((x[k] + e[k] - tg.lo[k]) / tg.spacing[k] - 1e-6)), a)
                r = np.arange(a, b + 1)
                idx.append(np.unique(np.mod(r, tg.shape[k])) if tg.is_periodic(k) else r)
            block = tab[np.ix_(*idx)][..., 0]
            assert np.isclose(float(rb.lo[0, i, j, 0]), block.min()) and np.isclose(float(rb.hi[0, i, j, 0]),
                                                                                     block.max()), (i, j)


@pytest.mark.parametrize("ebar", [[0.3, 0.4], [0.2, 0.0]])
def test_network_cells_per_node_match_the_common_windows_on_one_box(ebar):
    """With one box at every node the per-node windows of the cell bounds are the touched cells
    of that box: inside the common-length windows of nn_control_slices (which pad to the
    longest), equal where those do not pad; a zero component uses the nodes as cells."""
    from rovercore.bounds.nn_control_set import network_node_bounds, nn_control_slices

    ctrl, g = _mlp(), GRID
    e = np.asarray(ebar, float)
    boxes = np.broadcast_to(e, (1,) + g.shape + (2,))
    inf = np.inf * np.ones(1)
    rb = network_node_bounds(ctrl, g, boxes, -inf, inf)
    lo, hi, _ = nn_control_slices(ctrl, g, e[None], -inf, inf)
    assert np.all(np.asarray(rb.lo) >= np.asarray(lo) - 1e-6) and np.all(np.asarray(rb.hi) <= np.asarray(hi) + 1e-6)
    inner = slice(2, -2)
    assert np.allclose(np.asarray(rb.lo)[:, inner], np.asarray(lo)[:, inner], atol=1e-6)


def test_table_provenance_points_inside_the_node_s_box():
    err, g = _bounds()["regions"], GRID
    ctrl = _table()
    cs = control_set(ctrl, err, g, progress=False)
    node = (2, 3)
    box = np.asarray(node_boxes(err, g, [0.0]))[(0,) + node]
    x = np.array([g.axes[0][2], g.axes[1][3]])
    xh = cs.provenance.estimate(node, 0, which="lo")
    assert np.all(np.abs(xh - x) <= box + g.spacing + 1e-6)  # a node of a cell the box touches
    assert np.isclose(float(np.asarray(ctrl.one(jnp.asarray(xh, jnp.float32)))[0]),
                      float(np.asarray(cs.lo)[(0,) + node + (0,)]), atol=1e-5)


# -------------------------------------------------------------- provenance
def test_a_set_is_refused_for_another_bound_with_the_same_global_sup():
    g = rc.Grid([-1.0], [1.0], [41])
    dyn, ctrl, _ = _scalar_problem()
    x = g.axes[0]
    A = GridError(g, (0.1 + 0.2 * np.abs(x))[:, None])
    B = GridError(g, (0.3 - 0.2 * np.abs(x))[:, None])  # largest at 0, A at the ends: one global sup
    assert np.allclose(A.global_sup(0, 0), B.global_sup(0, 0))
    cs = control_set(ctrl, A, g, dynamics=dyn)
    check_provenance(cs, A, g, ctrl, dyn, 1.0)  # its own bound: accepted
    with pytest.raises(ValueError, match="per-node boxes"):
        check_provenance(cs, B, g, ctrl, dyn, 1.0)
    with pytest.raises(ValueError, match="per-node boxes|error"):
        rc.verify(dyn, ctrl, B, g, lambda s: 0.5 - jnp.abs(s[0]), 1.0, control_set=cs, progress=False)
    glob = control_set(ctrl, rc.BoxError([0.3]), g, dynamics=dyn)
    with pytest.raises(ValueError, match="error"):
        check_provenance(glob, A, g, ctrl, dyn, 1.0)


# ----------------------------------------------------------------- refusals
def test_refusals():
    dyn, ctrl, g = _scalar_problem(n=41)
    small = StateDependentError(lambda s, t: 0.1 + 0.0 * s, [-0.5], [1.0])
    with pytest.raises(ValueError, match="does not cover the verification grid"):
        control_set(ctrl, small, g, dynamics=dyn)
    coarse = GridError(rc.Grid([-0.9], [1.0], [5]), np.full((5, 1), 0.1))
    with pytest.raises(ValueError, match="does not cover"):
        control_set(ctrl, coarse, g, dynamics=dyn)
    two = StateDependentError(lambda s, t: jnp.array([0.1, 0.1]) + 0.0 * s[0], [-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="state components"):
        control_set(ctrl, two, g, dynamics=dyn)
    ok = StateDependentError(lambda s, t: 0.1 + 0.1 * jnp.abs(s), [-1.0], [1.0])
    with pytest.raises(ValueError, match="levels"):
        control_set(ctrl, ok, g, dynamics=dyn, levels=0)
    with pytest.raises(ValueError, match="state-dependent"):
        rc.verify(dyn, ctrl, ok, g, lambda s: 0.5 - jnp.abs(s[0]), 1.0, method="corners", progress=False)


def test_public_names():
    assert rc.StateDependentError is StateDependentError and rc.GridError is GridError
    assert rc.RegionError is RegionError
    assert {"StateDependentError", "GridError", "RegionError"} <= set(rc.__all__)


# ------------------------------------------------------------ periodic axes
def test_bounds_whose_at_disagrees_with_the_wrapping_are_refused_on_a_periodic_axis():
    """The control sets wrap neighbourhoods into the period; falsifiers call at() unwrapped.
    A RegionError splitting the periodic component, a domain wider than the period and a
    GridError periodic with another period are refused (naming the fix); the bounds whose
    at() agrees (exactly the period, a GridError on the same period) pass."""
    g = GRID  # periodic on axis 1, [-pi, pi]
    bad = {
        "partitions state component 1": RegionError([1], [[0.0]], [[0.1, 0.0], [0.1, 2.0]]),
        "reaches beyond the verification grid's period": StateDependentError(
            lambda s, t: jnp.array([0.05, 0.02 + 0.01 * s[1] ** 2]), [-1.0, -4.0], [1.0, 4.0]),
        "same lo and hi": GridError(rc.Grid([-1.0, -4.0], [1.0, 4.0], [9, 10], periodic_dims=1),
                                    np.full((9, 10, 2), 0.1)),
        "partitions state component 1 ": RegionError([0, 1], [[0.0], [1.0]], np.full((2, 2, 2), 0.1)),
    }
    for msg, err in bad.items():
        with pytest.raises(ValueError, match=msg.strip()):
            node_boxes(err, g, [0.0])
        with pytest.raises(ValueError, match=msg.strip()):
            control_set(rc.AnalyticController(lambda xh: xh[:1]), err, g, progress=False)
    # a sampled-data bound takes the wrapping of its base: the base is checked too
    dyn = rc.ControlAffineDynamics(lambda s, t: jnp.stack([s[1], 0.0 * s[0]]), lambda s, t: jnp.array([[0.0], [1.0]]),
                                   [-1.0], [1.0])
    with pytest.raises(ValueError, match="partitions state component 1"):
        node_boxes(SampledDataError(list(bad.values())[0], dyn, 0.05, g, 1.0), g, [0.0])
    for err in _bounds().values():  # exactly the period, the same periodic grid, a non-periodic split
        assert np.all(np.isfinite(node_boxes(err, g, [0.0])))
    # a non-periodic grid with the same boxes takes every one of them (nothing wraps there)
    flat = rc.Grid([-1.0, -4.0], [1.0, 4.0], [9, 10])
    for err in list(bad.values())[:2]:
        assert np.all(np.isfinite(node_boxes(err, flat, [0.0])))


def test_accepted_bounds_read_at_an_unwrapped_state_no_more_than_at_the_wrapped_one():
    """What makes the accepted bounds sound for a falsifier integrating unwrapped angles: at()
    beyond the period is either the wrapped state's value (a GridError on the same periodic
    grid, a RegionError not splitting the angle) or 0 (a function bound on exactly the period),
    never more; checked at random states 1 to 3 periods away."""
    g, rng = GRID, np.random.default_rng(11)
    xs = np.stack([rng.uniform(-1, 1, 400), rng.uniform(-np.pi, np.pi, 400)], 1)
    shift = np.zeros_like(xs)
    shift[:, 1] = 2 * np.pi * rng.choice([-3, -2, -1, 1, 2, 3], 400)
    for name, err in _bounds().items():
        f = jax.jit(jax.vmap(lambda s: err.at(s, 0.0)))
        here = np.asarray(f(jnp.asarray(xs, jnp.float32)))
        away = np.asarray(f(jnp.asarray(xs + shift, jnp.float32)))
        assert np.all(away <= here + 1e-5), name
        if name != "function":
            np.testing.assert_allclose(away, here, rtol=1e-4, atol=1e-5, err_msg=name)


def test_exact_table_range_names_the_rounded_up_level_box_and_the_fixes():
    """range='exact' bounds each level box at every node: a table whose margin holds each
    node's own box but not the largest level box is refused, saying so, and range='touched'
    (each node's own box) passes."""
    g = rc.Grid([-1.0], [1.0], [41])
    x = g.axes[0]
    err = GridError(g, (0.01 + 0.5 * np.exp(-(x / 0.2) ** 2))[:, None])  # 0.51 at the centre, 0.01 at the edges
    tg = rc.Grid([-1.2], [1.2], [49])
    dyn = rc.ControlAffineDynamics(lambda s, t: 0.0 * s, lambda s, t: jnp.eye(1), [-1.0], [1.0])
    with pytest.raises(ValueError, match="rounded-up level boxes") as info:
        control_set(rc.TabulatedController(tg, -tg.axes[0]).with_bounds(range="exact"), err, g, dynamics=dyn,
                    progress=False)
    assert "range='touched'" in str(info.value) and "not the node's own error box" in str(info.value)
    cs = control_set(rc.TabulatedController(tg, -tg.axes[0]).with_bounds(range="touched"), err, g, dynamics=dyn,
                     progress=False)
    assert np.all(np.isfinite(np.asarray(cs.lo)))
