"""Window min/max and tabulated control sets against brute force."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import rovercore as rc
from rovercore.bounds.window import window_extreme_1d


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 30), st.integers(0, 10_000), st.sampled_from(["min", "max"]), st.data())
def test_window_extreme_equals_brute_force(n, seed, kind, data):
    L = data.draw(st.integers(1, n))
    rng = np.random.default_rng(seed)
    a = rng.integers(-5, 5, (3, n)).astype(np.float32)  # ties on purpose
    idx = np.broadcast_to(np.arange(n), a.shape).astype(np.int32)
    # jitted: one compilation per drawn shape instead of one per primitive in eager mode
    v, i = jax.jit(window_extreme_1d, static_argnums=(1, 2, 3))(jnp.asarray(a), L, 1, kind, jnp.asarray(idx))
    op = np.min if kind == "min" else np.max
    brute = np.stack([op(a[:, j:j + L], axis=1) for j in range(n - L + 1)], 1)
    np.testing.assert_array_equal(np.asarray(v), brute)
    # provenance: the carried index points at a node inside the window holding that value
    i = np.asarray(i)
    for r in range(3):
        for j in range(n - L + 1):
            assert j <= i[r, j] < j + L and a[r, i[r, j]] == brute[r, j]


def brute_table_range(tg, table, grid, ebar):
    """Min/max over the nodes of every table cell touched by each node's error box."""
    lo = np.empty(grid.shape)
    hi = np.empty(grid.shape)
    axes = grid.axes
    for node in itertools.product(*[range(s) for s in grid.shape]):
        ranges = []
        for k, i in enumerate(node):
            x = axes[k][i]
            a = (x - ebar[k] - tg.lo[k]) / tg.spacing[k]
            b = (x + ebar[k] - tg.lo[k]) / tg.spacing[k]
            j0, j1 = int(np.floor(a + 1e-6)), int(np.ceil(b - 1e-6))
            j1 = max(j1, j0)
            js = np.arange(j0, j1 + 1)
            ranges.append(np.mod(js, tg.shape[k]) if tg.is_periodic(k) else js)
        block = table[np.ix_(*ranges)]
        lo[node], hi[node] = block.min(), block.max()
    return lo, hi


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.booleans(), st.data())
def test_table_control_set_equals_brute_force(seed, periodic, data):
    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(3, 9, 2))
    per = (1,) if periodic else ()
    tg = rc.Grid([0.0, 0.0], [1.0, 1.0], shape, periodic_dims=per)
    table = rng.standard_normal(shape).astype(np.float32)
    ctrl = rc.TabulatedController(tg, table)
    dx = tg.spacing
    # window sizes from one node (ebar = 0) to the whole periodic axis
    e0 = data.draw(st.sampled_from([0.0, 0.3 * dx[0], dx[0], 1.7 * dx[0]]))
    e1 = data.draw(st.sampled_from([0.0, 0.5 * dx[1], 2.0 * dx[1], 1.0 if periodic else 0.9 * dx[1]]))
    # verification grid: the table grid shrunk by the error margin on the non-periodic axis
    m0 = int(np.ceil(e0 / dx[0] - 1e-9))
    if shape[0] - 2 * m0 < 2:
        return
    g_lo = [tg.axes[0][m0], 0.0]
    g_hi = [tg.axes[0][shape[0] - 1 - m0], 1.0]
    grid = rc.Grid(g_lo, g_hi, [shape[0] - 2 * m0, shape[1]], periodic_dims=per)
    if not periodic:
        m1 = int(np.ceil(e1 / dx[1] - 1e-9))
        if shape[1] - 2 * m1 < 2:
            return
        grid = rc.Grid([g_lo[0], tg.axes[1][m1]], [g_hi[0], tg.axes[1][shape[1] - 1 - m1]],
                       [grid.shape[0], shape[1] - 2 * m1])
    cs = rc.control_set(ctrl, rc.BoxError([e0, e1]), grid)
    lo, hi = brute_table_range(tg, table, grid, [e0, e1])
    np.testing.assert_allclose(np.asarray(cs.lo[0, ..., 0]), lo)
    np.testing.assert_allclose(np.asarray(cs.hi[0, ..., 0]), hi)
    # provenance: the table node holding each extreme, inside a touched cell
    for node in [(0, 0), tuple(s - 1 for s in grid.shape)]:
        xh = cs.provenance.estimate(node, 0, which="lo")
        # float32 interpolation at a node: exact up to round-off in the cell weights
        assert float(ctrl(xh[None])[0, 0]) == pytest.approx(lo[node], abs=1e-5)
        x = np.array([grid.axes[k][node[k]] for k in range(2)])
        gap = np.abs(xh - x)
        if periodic:
            gap[1] = min(gap[1], 1.0 - gap[1])
        assert np.all(gap <= np.array([e0, e1]) + np.array(dx) + 1e-9)


def test_table_control_set_contains_interpolant_samples():
    rng = np.random.default_rng(3)
    tg = rc.Grid([0.0, -np.pi], [4.0, np.pi], [21, 16], periodic_dims=1)
    ctrl = rc.TabulatedController(tg, np.sin(tg.states()[..., 1]) * tg.states()[..., 0])
    grid = rc.Grid([1.0, -np.pi], [3.0, np.pi], [11, 16], periodic_dims=1)
    ebar = np.array([0.33, 0.5])
    cs = rc.control_set(ctrl, rc.BoxError(ebar), grid)
    x = grid.states().reshape(-1, 2)
    for _ in range(20):
        e = rng.uniform(-1, 1, x.shape) * ebar
        u = np.asarray(ctrl(x + e, out_of_bounds="raise"))[:, 0].reshape(grid.shape)
        assert np.all(u >= np.asarray(cs.lo[0, ..., 0]) - 1e-5)
        assert np.all(u <= np.asarray(cs.hi[0, ..., 0]) + 1e-5)


def test_box_leaving_the_table_is_a_clear_error():
    tg = rc.Grid([0.0], [1.0], [11])
    ctrl = rc.TabulatedController(tg, np.linspace(0, 1, 11))
    with pytest.raises(ValueError, match="leaves the table's domain"):
        rc.control_set(ctrl, rc.BoxError([0.05]), tg)
    with pytest.raises(ValueError, match="table must have shape"):
        rc.TabulatedController(tg, np.ones(5))
    with pytest.raises(ValueError, match="non-finite"):
        rc.TabulatedController(tg, np.full(11, np.nan))


def test_windows_near_the_tables_end_stay_inside_it():
    # nodes whose boxes touch two cells give every window length 2; a node just below the
    # table's last node touches one, and its window must not run past the end (it read NaN)
    tg = rc.Grid([0.0], [1.0], [11])
    ctrl = rc.TabulatedController(tg, np.linspace(0.0, 1.0, 11) ** 2)
    grid = rc.Grid([0.05], [1.0 - 1e-7], [4])
    cs = rc.control_set(ctrl, rc.BoxError([0.0]), grid)
    u = np.asarray(ctrl(grid.states().reshape(-1, 1)))[:, 0]
    assert np.all(np.isfinite(np.asarray(cs.lo))) and np.all(np.isfinite(np.asarray(cs.hi)))
    assert np.all(np.asarray(cs.lo[0, :, 0]) <= u + 1e-6) and np.all(np.asarray(cs.hi[0, :, 0]) >= u - 1e-6)
