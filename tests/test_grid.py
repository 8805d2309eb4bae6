import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from rovercore import Grid


def test_axes_spacing_periodic():
    g = Grid([0, -1, -np.pi], [20, 1, np.pi], [11, 5, 8], periodic_dims=2)
    assert g.spacing == pytest.approx((2.0, 0.5, 2 * np.pi / 8))
    assert g.axes[2][-1] == pytest.approx(np.pi - 2 * np.pi / 8)  # hi excluded on a periodic axis
    assert g.axes[0][-1] == pytest.approx(20.0)
    assert g.states().shape == (11, 5, 8, 3)
    assert g.cell_volume == pytest.approx(2.0 * 0.5 * 2 * np.pi / 8)


@pytest.mark.parametrize("kwargs, match", [
    (dict(lo=[1], hi=[0], shape=[5]), "lo must be < hi"),
    (dict(lo=[0], hi=[1], shape=[1]), "at least 2 nodes"),
    (dict(lo=[0, 0], hi=[1], shape=[5, 5]), "same length"),
    (dict(lo=[np.nan], hi=[1], shape=[5]), "finite"),
    (dict(lo=[0], hi=[1], shape=[5], periodic_dims=[3]), "periodic_dims"),
])
def test_bad_grids_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Grid(**kwargs)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3), st.integers(0, 10_000), st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3))
def test_interpolation_reproduces_affine(ndim, seed, c0, c1, c2):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-5, 0, ndim)
    hi = lo + rng.uniform(0.5, 5, ndim)
    g = Grid(lo, hi, rng.integers(2, 9, ndim))
    coef = np.array([c0, c1, c2])[:ndim]
    f = lambda x: x @ coef + 0.7
    vals = f(g.states())
    x = rng.uniform(lo, hi, (50, ndim))
    got = np.asarray(g.interpolate(jnp.asarray(vals, jnp.float32), jnp.asarray(x, jnp.float32)))
    assert np.all(np.abs(got - f(x)) <= 2e-4 * (1 + np.abs(f(x))))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(-3, 3))
def test_interpolation_wraps_periodic_axis(seed, turns):
    rng = np.random.default_rng(seed)
    g = Grid([0.0, -np.pi], [1.0, np.pi], [5, 16], periodic_dims=1)
    vals = np.sin(g.states()[..., 1]) + g.states()[..., 0]
    x = np.stack([rng.uniform(0, 1, 20), rng.uniform(-np.pi, np.pi, 20)], -1)
    shifted = x + np.array([0.0, 2 * np.pi * turns])
    a = np.asarray(g.interpolate(vals, x))
    b = np.asarray(g.interpolate(vals, shifted))
    np.testing.assert_allclose(a, b, atol=1e-4)
    # between the last node and hi the interpolant blends the last node with the first
    last = g.axes[1][-1]
    mid = np.array([[0.0, (last + np.pi) / 2]])
    assert float(g.interpolate(vals, mid)[0]) == pytest.approx((vals[0, -1] + vals[0, 0]) / 2, abs=1e-5)


def test_out_of_domain_raises_or_nan_never_clamps():
    g = Grid([0, 0], [1, 1], [3, 3])
    vals = np.ones((3, 3))
    with pytest.raises(ValueError, match="outside the grid"):
        g.interpolate(vals, np.array([1.5, 0.5]))
    out = np.asarray(g.interpolate(vals, np.array([[1.5, 0.5], [0.5, 0.5]]), out_of_bounds="nan"))
    assert np.isnan(out[0]) and out[1] == pytest.approx(1.0)
    # the upper bound itself is inside
    assert float(g.interpolate(vals, np.array([1.0, 1.0]))) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shape"):
        g.interpolate(np.ones((2, 3)), np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match="states must have shape"):
        g.interpolate(vals, np.array([0.5, 0.5, 0.5]))


def test_nearest_index_is_a_lookup():
    g = Grid([0, -np.pi], [1, np.pi], [11, 8], periodic_dims=1)
    idx = np.asarray(g.nearest_index(np.array([[0.26, np.pi - 0.01]])))
    assert idx.tolist() == [[3, 0]]  # theta near pi wraps to the node at -pi


@settings(max_examples=10, deadline=None)
@given(st.integers(1, 3), st.integers(0, 10_000), st.booleans(), st.integers(0, 2))
def test_interpolate_one_equals_interpolate(ndim, seed, periodic, trailing):
    import jax

    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(2, 7, ndim))
    g = Grid([-1.0] * ndim, [2.0] * ndim, shape, periodic_dims=(ndim - 1,) if periodic else ())
    vals = rng.standard_normal(shape + (3,) * trailing).astype(np.float32)
    # inside, outside, on the upper edge, and NaN
    x = rng.uniform(-2.0, 3.0, (200, ndim)).astype(np.float32)
    x[0] = 2.0
    x[1, 0] = np.nan
    ref = np.asarray(g.interpolate(vals, x, out_of_bounds="nan"))
    one = np.asarray(jax.vmap(lambda s: g.interpolate_one(g.pad_periodic(vals), s))(jnp.asarray(x)))
    np.testing.assert_allclose(one, ref, atol=1e-5, equal_nan=True)
    assert np.isnan(one[1]).all() and np.isfinite(one[0]).all()
    with pytest.raises(ValueError, match="one state"):
        g.interpolate_one(g.pad_periodic(vals), jnp.zeros((2, ndim)))


@settings(max_examples=10, deadline=None)
@given(st.integers(1, 3), st.integers(0, 10_000), st.booleans())
def test_cell_corners_are_the_nodes_of_the_cell(ndim, seed, periodic):
    # enumeration: the corners of x's cell are the nodes floor(pos) + {0, 1} per axis (wrapped on
    # the periodic axis, the last cell on the upper edge of a bounded one); NaN outside
    import itertools

    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(2, 7, ndim))
    g = Grid([-1.0] * ndim, [2.0] * ndim, shape, periodic_dims=(ndim - 1,) if periodic else ())
    vals = rng.standard_normal(shape).astype(np.float32)
    pad = g.pad_periodic(vals)
    for x in rng.uniform(-1.0, 2.0, (20, ndim)).astype(np.float32).tolist() + [[2.0] * ndim]:
        got = np.asarray(g.cell_corners(pad, jnp.asarray(x, jnp.float32)))
        pos = (np.asarray(x) - np.asarray(g.lo)) / np.asarray(g.spacing)
        base = [int(np.floor(p)) % n if g.is_periodic(i) else min(int(np.floor(p)), n - 2)
                for i, (p, n) in enumerate(zip(pos, shape))]
        for off in itertools.product((0, 1), repeat=ndim):
            node = tuple((b + o) % n for b, o, n in zip(base, off, shape))
            assert got[off] == vals[node]
    if not periodic or ndim > 1:
        assert np.isnan(np.asarray(g.cell_corners(pad, jnp.full(ndim, 5.0, jnp.float32)))).all()


def test_value_gradients_closed_form_and_computed_once():
    from rovercore import ValueFunction

    g = Grid([0, -1, -np.pi], [20, 1, np.pi], [11, 5, 16], periodic_dims=2)
    X, Y, TH = (g.states()[..., i] for i in range(3))
    V = 2 * X - 3 * Y + np.sin(TH)
    vf = ValueFunction(np.stack([V, -0.5 * V]), np.array([0.0, -1.0]), g)
    G = np.asarray(vf.gradients)
    assert G.shape == (2, 11, 5, 16, 3) and G.dtype == np.float32
    h = g.spacing[2]
    # linear axes exact up to the boundary (one-sided there); the periodic axis wraps: the central
    # difference of sin is cos(theta) sin(h) / h at every node, the first and last included
    want = np.stack([np.full_like(X, 2.0), np.full_like(X, -3.0), np.cos(TH) * np.sin(h) / h], -1)
    np.testing.assert_allclose(G[0], want, atol=2e-5)
    np.testing.assert_allclose(G[1], -0.5 * want, atol=2e-5)
    assert vf.gradients is vf.gradients  # cached: the steering users share one copy
