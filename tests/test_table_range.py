"""Exact range of a table's interpolant over error boxes (rovercore.bounds.table).

Oracles: enumeration of the box's candidate points written here in NumPy (the box edges
and the table nodes inside it, evaluated through the controller), and random samples
of the box (never below the lower bound, never above the upper)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import rovercore as rc
from rovercore import falsify
from rovercore.bounds import table as tb
from rovercore.controllers import Controller


def candidates(tg, x, ebar):
    """Per axis: the box's two edges and the table nodes inside it (wrapped on periodic axes)."""
    out = []
    for k in range(tg.ndim):
        lo, hi = x[k] - ebar[k], x[k] + ebar[k]
        nodes = tg.lo[k] + tg.spacing[k] * np.arange(-3 * tg.shape[k], 4 * tg.shape[k])
        inside = nodes[(nodes >= lo - 1e-9) & (nodes <= hi + 1e-9)]
        out.append(np.concatenate([[lo, hi], inside]))
    return out


def wrap(tg, pts):
    pts = np.array(pts, float)
    for k in tg.periodic_dims:
        P = tg.hi[k] - tg.lo[k]
        pts[..., k] = tg.lo[k] + np.mod(pts[..., k] - tg.lo[k], P)
    return pts


def enumerated_range(ctrl, x, ebar):
    pts = wrap(ctrl.grid, list(itertools.product(*candidates(ctrl.grid, x, ebar))))
    # padded to a power of two with copies of the first point (the extremes are unchanged): a few
    # array shapes, so the controller is compiled a few times, not once per box
    n = len(pts)
    pts = np.concatenate([pts, np.repeat(pts[:1], (1 << (n - 1).bit_length()) - n, 0)])
    v = np.asarray(ctrl(jnp.asarray(pts, jnp.float32), out_of_bounds="raise"))[:, 0]
    return v.min(), v.max()


def random_problem(seed, periodic, ndim):
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(4, 9, ndim))
    per = (ndim - 1,) if periodic else ()
    tg = rc.Grid([0.0] * ndim, [1.0] * ndim, shape, periodic_dims=per)
    return rng, tg, rc.TabulatedController(tg, rng.standard_normal(shape).astype(np.float32))


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 10_000), st.booleans(), st.sampled_from([1, 2, 3]), st.booleans(), st.data())
def test_exact_range_equals_candidate_enumeration(seed, periodic, ndim, aligned, data):
    rng, tg, ctrl = random_problem(seed, periodic, ndim)
    # half-widths from zero through whole cells to (periodic) the whole period
    fr = [data.draw(st.sampled_from([0.0, 0.3, 1.0, 1.6, 2.5])) for _ in range(ndim)]
    ebar = np.array(fr) * np.asarray(tg.spacing)
    if periodic and data.draw(st.booleans()):
        ebar[-1] = 0.6  # wider than the period
    # verification grid inside the table by the error on non-periodic axes: on the table's
    # nodes (slices), or anywhere (gathers)
    lo, hi, shape = [], [], []
    for k in range(ndim):
        if tg.is_periodic(k):
            lo.append(0.0), hi.append(1.0), shape.append(tg.shape[k] if aligned else tg.shape[k] + 3)
            continue
        a, b = ebar[k] + 1e-7, 1.0 - ebar[k] - 1e-7
        if b - a < 1e-3:
            return
        if aligned:
            i0, i1 = int(np.ceil(a / tg.spacing[k] - 1e-9)), int(np.floor(b / tg.spacing[k] + 1e-9))
            if i1 - i0 < 1:
                return
            lo.append(tg.axes[k][i0]), hi.append(tg.axes[k][i1]), shape.append(i1 - i0 + 1)
        else:
            lo.append(a), hi.append(b), shape.append(int(rng.integers(2, 7)))
    grid = rc.Grid(lo, hi, shape, periodic_dims=tg.periodic_dims)
    cs = rc.control_set(ctrl.with_bounds(range="exact"), rc.BoxError(ebar), grid)
    assert cs.exact and "exact range" in cs.method
    touched = rc.control_set(ctrl, rc.BoxError(ebar), grid)
    elo, ehi = np.asarray(cs.lo[0, ..., 0]), np.asarray(cs.hi[0, ..., 0])
    X = grid.states()
    for node in itertools.islice(np.ndindex(*grid.shape), 40):
        mn, mx = enumerated_range(ctrl, X[node], ebar)
        assert elo[node] == pytest.approx(mn, abs=1e-5) and ehi[node] == pytest.approx(mx, abs=1e-5)
    # inside the touched-cell set (which reaches up to a cell further)
    assert np.all(elo >= np.asarray(touched.lo[0, ..., 0]) - 1e-5)
    assert np.all(ehi <= np.asarray(touched.hi[0, ..., 0]) + 1e-5)
    # sound: samples of the box stay inside
    x = X.reshape(-1, ndim)
    for _ in range(5):
        u = np.asarray(ctrl(jnp.asarray(wrap(tg, x + rng.uniform(-1, 1, x.shape) * ebar), jnp.float32)))
        u = u[:, 0].reshape(grid.shape)
        assert np.all(u >= elo - 1e-5) and np.all(u <= ehi + 1e-5)
    # provenance: a point of the box where the interpolant takes the extreme
    node = tuple(s // 2 for s in grid.shape)
    for which, val in (("lo", elo[node]), ("hi", ehi[node])):
        xh = cs.provenance.estimate(node, 0, which=which)
        assert np.all(np.abs(xh - X[node]) <= ebar + 1e-6)
        assert float(ctrl(jnp.asarray(wrap(tg, xh)[None], jnp.float32))[0, 0]) == pytest.approx(val, abs=1e-5)


def test_exact_range_is_tighter_where_the_table_switches():
    # a step from -1 to 1 between two nodes: the touched cells see both sides from a node one
    # cell away, the exact range over a box that stays on one side does not
    tg = rc.Grid([0.0], [1.0], [11])
    ctrl = rc.TabulatedController(tg, np.where(tg.axes[0] < 0.55, -1.0, 1.0))
    grid = rc.Grid([0.2], [0.8], [7])
    err = rc.BoxError([0.04])
    exact = rc.control_set(ctrl.with_bounds(range="exact"), err, grid)
    touched = rc.control_set(ctrl, err, grid)
    # node 0.4: box [0.36, 0.44], all on the -1 side; its touched cells reach 0.3 .. 0.5
    i = int(np.argmin(np.abs(grid.axes[0] - 0.4)))
    assert float(exact.hi[0, i, 0]) == pytest.approx(-1.0)
    # node 0.5: the box reaches 0.54, where the interpolant is 2 * (0.54 - 0.5) / 0.1 - 1 = -0.2
    j = int(np.argmin(np.abs(grid.axes[0] - 0.5)))
    assert float(exact.hi[0, j, 0]) == pytest.approx(-0.2, abs=1e-5)
    assert float(touched.hi[0, j, 0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="range must be"):
        ctrl.with_bounds(range="nodes")
    with pytest.raises(ValueError, match="leaves the table's domain"):
        rc.control_set(ctrl.with_bounds(range="exact"), rc.BoxError([0.3]), grid)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 10_000), st.booleans())
def test_box_argmin_attains_the_enumerated_extreme(seed, periodic):
    rng, tg, ctrl = random_problem(seed, periodic, 3)
    ebar_max = 1.7 * np.asarray(tg.spacing)
    widths = tb.box_widths(tg, ebar_max)
    t2 = tb.padded_table(ctrl)
    argmin = jax.jit(lambda x, e, c: tb.box_argmin(ctrl, t2, x, e, c, widths))
    for _ in range(3):
        ebar = np.minimum(ebar_max * rng.uniform(0, 1, 3), 0.45)
        x = rng.uniform(ebar, 1.0 - ebar)
        for c in (1.0, -1.0):
            e = np.asarray(argmin(jnp.asarray(x, jnp.float32), jnp.asarray(ebar, jnp.float32),
                                  jnp.asarray([c], jnp.float32)))
            assert np.all(np.abs(e) <= ebar + 1e-6)
            got = c * float(ctrl(jnp.asarray(wrap(tg, x + e)[None], jnp.float32))[0, 0])
            mn, mx = enumerated_range(ctrl, x, ebar)
            assert got == pytest.approx(mn if c > 0 else -mx, abs=1e-5)


def test_value_guided_uses_the_exact_table_extremes():
    # a non-monotone table (u = -x + 0.8 sin 6x): corners and a short search can miss its
    # extremes inside the box; the exact enumeration cannot
    from test_verify import integrator

    tg = rc.Grid([-4.0], [4.0], [801])
    table = rc.TabulatedController(tg, -tg.axes[0] + 0.8 * np.sin(6 * tg.axes[0]))

    class Law(Controller):  # the same interpolant, not a table: the default corners + gradient search
        def one(self, xhat):
            return table.one(xhat)

        def describe(self):
            return {"type": "Law"}

    g = rc.Grid([-2.5], [2.5], [251])
    fail = lambda x: 1.0 - jnp.abs(x[0])
    err = rc.BoxError([1.2])
    ver = rc.verify(integrator(), table, err, g, fail, 2.0, progress=False)
    states = np.linspace(-0.95, 0.95, 77)[:, None]
    exact = falsify.value_guided(integrator(), table, err, fail, states, ver, keep_errors=True, progress=False)
    corners = falsify.value_guided(integrator(), Law(), err, fail, states, ver, progress=False)
    assert "exact table extremes" in exact.method and "corners" in corners.method
    # strictly more: a tie would not show that the exact extremes find what corners miss
    assert exact.falsified.sum() > corners.falsified.sum()
    assert np.all(np.abs(exact.errors) <= 1.2 + 1e-6)
    b = int(np.argmax(exact.falsified))  # the signal replays to a real failure
    m, _ = falsify.simulate(integrator(), table, fail, jnp.asarray(states[b], jnp.float32),
                            jnp.asarray(exact.errors[b]), 0.01)
    assert float(m) <= 0


def test_best_of_takes_each_states_lowest_minimum_and_its_signal():
    s = np.zeros((3, 1))
    a = falsify.Falsification(s, np.array([0.5, -0.1, np.nan]), np.full((3, 2, 1), 1.0), "a")
    b = falsify.Falsification(s, np.array([0.2, 0.3, 0.4]), np.full((3, 2, 1), 2.0), "b")
    best = falsify.best_of(a, b)
    np.testing.assert_array_equal(best.min_l, [0.2, -0.1, 0.4])
    np.testing.assert_array_equal(best.errors[:, 0, 0], [2.0, 1.0, 2.0])
    assert best.method == "a + b"
    with pytest.raises(ValueError, match="different states"):
        falsify.best_of(a, falsify.Falsification(np.ones((3, 1)), b.min_l, b.errors, "c"))


@pytest.mark.parametrize("ratio", [2, 3])
def test_refined_grid_slices_per_residue_class_and_matches_the_gather(ratio):
    rng = np.random.default_rng(ratio)
    tg = rc.Grid([0.0, 0.0, -np.pi], [3.0, 2.0, np.pi], (16, 11, 12), periodic_dims=2)
    ctrl = rc.TabulatedController(tg, rng.uniform(-1, 1, tg.shape).astype(np.float32))
    ebar = np.array([0.25, 0.1, 0.3])
    # a grid `ratio` times finer than the table, inside it by more than the error
    h = np.asarray(tg.spacing)
    lo, hi = [2 * h[0], 2 * h[1], -np.pi], [3.0 - 2 * h[0], 2.0 - 2 * h[1], np.pi]
    shape = [int(round((hi[k] - lo[k]) / h[k] * ratio)) + 1 for k in range(2)] + [tg.shape[2] * ratio]
    grid = rc.Grid(lo, hi, shape, periodic_dims=2)
    plans = tb._plans(tg, grid, ebar)
    assert not any(p.run for p in plans)  # the whole grid would gather
    assert [len(tb.residue_classes(p)) for p in plans] == [ratio] * 3
    lo_s, hi_s = tb.interpolant_range(ctrl, grid, ebar, -np.inf, np.inf)
    widths = tuple(p.width for p in plans)
    lo_g, hi_g = tb._range(ctrl.table, tuple(p.arrays() for p in plans), (False, False, True),
                           (False, False, False), widths)
    np.testing.assert_array_equal(np.asarray(lo_s), np.asarray(lo_g))
    np.testing.assert_array_equal(np.asarray(hi_s), np.asarray(hi_g))
    X = grid.states()
    for node in [(0, 0, 0), tuple(s // 2 for s in grid.shape), tuple(s - 1 for s in grid.shape)]:
        mn, mx = enumerated_range(ctrl, X[node], ebar)
        assert float(lo_s[node][0]) == pytest.approx(mn, abs=1e-5) and float(hi_s[node][0]) == pytest.approx(mx, abs=1e-5)


def test_tables_are_pytrees_sharing_one_compiled_extreme_search():
    tg = rc.Grid([-1.0], [1.0], [41])
    a = rc.TabulatedController(tg, np.sin(3 * tg.axes[0]))
    b = rc.TabulatedController(tg, np.cos(5 * tg.axes[0]))
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    evaluate = jax.jit(lambda ctrl, x: ctrl.one(x))
    x = jnp.array([0.33], jnp.float32)
    for ctrl in (a, b):  # the table is an argument: each controller's own numbers
        np.testing.assert_allclose(np.asarray(evaluate(ctrl, x)), np.asarray(ctrl.one(x)), rtol=0, atol=0)
    assert evaluate._cache_size() == 1
    ebar = np.array([0.2])
    before = tb._extreme_search._cache_size()
    for ctrl in (a, b):
        dense = np.asarray(ctrl(jnp.asarray(np.linspace(0.33 - 0.2, 0.33 + 0.2, 2001)[:, None], jnp.float32)))
        for which, extreme in (("lo", dense.min()), ("hi", dense.max())):
            e = tb.interpolant_extreme_error(ctrl, np.array([0.33]), ebar, 0, which)
            assert abs(e[0]) <= 0.2 + 1e-6
            u = float(ctrl.one(jnp.asarray(0.33 + e, jnp.float32))[0])
            assert (u <= extreme + 1e-5) if which == "lo" else (u >= extreme - 1e-5)
    assert tb._extreme_search._cache_size() - before <= 1  # one program for both tables
