"""State-dependent error bounds (rovercore.state_error): sups and infs over state boxes and
time intervals against dense sampling of ``at``, the interpolation rules, the global boxes
the box consumers see, and the refusals."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rovercore.grid import Grid
from rovercore.perception import error_bound, error_inf, error_sup
from rovercore.state_error import GridError, RegionError, StateDependentError, is_state_dependent


def _dense(err, lo, hi, t0, t1, rng, k=400):
    """ebar at k random states of the box [lo, hi] (n,) and times in [t0, t1] plus its corners: (k', n)."""
    n = len(lo)
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T
    u = np.concatenate([corners, rng.uniform(0, 1, (k, n))])
    xs = lo + u * (hi - lo)
    ts = np.concatenate([np.where(np.arange(len(corners)) % 2 == 0, t0, t1), rng.uniform(t0, t1, k)])
    f = jax.jit(jax.vmap(lambda x, t: err.at(x, t)))
    return np.asarray(f(jnp.asarray(xs, jnp.float32), jnp.asarray(ts, jnp.float32)), float)


def _random_boxes(rng, dlo, dhi, B):
    a = rng.uniform(dlo, dhi, (B, len(dlo)))
    b = rng.uniform(dlo, dhi, (B, len(dlo)))
    return np.minimum(a, b), np.maximum(a, b)


BOUNDS = {
    "affine-abs": lambda: StateDependentError(lambda x, t: 0.05 + jnp.array([0.3, 0.1]) * jnp.abs(x[::-1]),
                                              [-2.0, -1.0], [3.0, 1.5]),
    "time-varying": lambda: StateDependentError(
        lambda x, t: jnp.array([0.1 + 0.2 * jnp.sin(x[0]) ** 2 + 0.05 * t, 0.2 * jnp.exp(-x[1] ** 2)]),
        [-2.0, -1.0], [3.0, 1.5]),
    "grid": lambda: GridError(Grid([-2.0, -1.0], [3.0, 1.5], [11, 7]),
                              np.random.default_rng(5).uniform(0.0, 0.4, (11, 7, 2))),
    "grid-times": lambda: GridError(Grid([-2.0, -1.0], [3.0, 1.5], [9, 6]),
                                    np.random.default_rng(6).uniform(0.0, 0.4, (3, 9, 6, 2)), times=[0.0, 0.7, 2.0]),
    "regions": lambda: RegionError([1], [[-0.5, 0.0, 0.8]], [[0.3, 0.2], [0.1, 0.05], [0.15, 0.1], [0.4, 0.3]]),
}


@pytest.mark.parametrize("name", sorted(BOUNDS))
def test_sup_and_inf_over_boxes_contain_dense_samples(name):
    """sup_box >= every sampled ebar in the box (and the times), inf_box <= every one, both >= 0;
    the global sup / inf (what error_sup / error_inf give) bound every box's."""
    err = BOUNDS[name]()
    rng = np.random.default_rng(1)
    dlo, dhi = np.array([-2.0, -1.0]), np.array([3.0, 1.5])
    lo, hi = _random_boxes(rng, dlo, dhi, 24)
    t0, t1 = 0.2, 1.1
    sup, inf = err.sup_box(lo, hi, t0, t1), err.inf_box(lo, hi, t0, t1)
    assert sup.shape == inf.shape == (24, 2)
    assert np.all(inf >= 0) and np.all(inf <= sup + 1e-7)
    gsup, ginf = error_sup(err, t0, t1, 2), error_inf(err, t0, t1, 2)
    assert np.all(gsup >= sup.max(0) - 1e-6) and np.all(ginf <= inf.min(0) + 1e-6)
    for b in range(len(lo)):
        vals = _dense(err, lo[b], hi[b], t0, t1, rng)
        assert np.all(vals <= sup[b] * (1 + 1e-5) + 1e-6), (name, b)
        assert np.all(vals >= inf[b] * (1 - 1e-5) - 1e-6), (name, b)


def test_grid_error_is_tight_under_its_rule():
    """Multilinear in x: the sup over a box is attained at a node of a touched cell, so the max of
    dense samples over a box of whole cells equals sup_box."""
    g = Grid([0.0, 0.0], [1.0, 1.0], [6, 6])
    vals = np.random.default_rng(2).uniform(0, 1, (6, 6, 2))
    err = GridError(g, vals)
    lo, hi = np.array([[0.2, 0.4]]), np.array([[0.6, 0.8]])
    assert np.allclose(err.sup_box(lo, hi, 0, 0)[0], vals[1:4, 2:5].reshape(-1, 2).max(0))
    assert np.allclose(err.inf_box(lo, hi, 0, 0)[0], vals[1:4, 2:5].reshape(-1, 2).min(0))
    # at a node: the node's value; between nodes: the multilinear interpolation
    assert np.allclose(np.asarray(err.at(jnp.array([0.2, 0.4]), 0.0)), vals[1, 2], atol=1e-6)
    mid = np.asarray(err.at(jnp.array([0.3, 0.4]), 0.0))
    assert np.allclose(mid, 0.5 * (vals[1, 2] + vals[2, 2]), atol=1e-6)


def test_region_edges_belong_to_the_bin_above_and_boxes_touching_an_edge_take_both():
    err = RegionError([0], [[1.0]], [[0.1], [0.5]])
    assert float(err.at(jnp.array([1.0]), 0.0)[0]) == pytest.approx(0.5)
    assert float(err.at(jnp.array([0.999]), 0.0)[0]) == pytest.approx(0.1)
    assert err.sup_box([[0.0]], [[1.0]])[0, 0] == pytest.approx(0.5)  # the closed box touches x = 1
    assert err.inf_box([[1.0]], [[2.0]])[0, 0] == pytest.approx(0.1)


def test_outside_the_domain_at_is_zero_and_boxes_are_refused():
    err = StateDependentError(lambda x, t: 0.1 + 0.0 * x, [-1.0], [1.0])
    assert float(err.at(jnp.array([1.5]), 0.0)[0]) == 0.0
    with pytest.raises(ValueError, match="domain"):
        err.sup_box([[0.5]], [[1.5]], 0, 0)
    ge = GridError(Grid([0.0], [1.0], [5]), np.full((5, 1), 0.2))
    with pytest.raises(ValueError, match="leaves the GridError's grid"):
        ge.sup_box([[0.5]], [[1.2]], 0, 0)


def test_box_consumers_get_the_global_box():
    err = StateDependentError(lambda x, t: 0.1 + 0.2 * jnp.abs(x), [-2.0], [2.0])
    assert is_state_dependent(err) and err.time_invariant
    assert error_bound(err, 0.0, 1)[0] == pytest.approx(0.5, abs=1e-5)
    assert error_inf(err, 0.0, 1.0, 1)[0] == pytest.approx(0.1, abs=1e-5)
    assert not StateDependentError(lambda x, t: 0.1 + 0.0 * x + 0.1 * t, [-2.0], [2.0]).time_invariant
    assert err.scaled(2.0).sup_box([[1.0]], [[1.0]], 0, 0)[0, 0] == pytest.approx(0.6, abs=1e-5)


@pytest.mark.parametrize("make, match", [
    (lambda: StateDependentError(lambda x, t: -0.1 + 0.0 * x, [-1.0], [1.0]), "negative"),
    (lambda: StateDependentError(lambda x, t: jnp.zeros(2), [-1.0], [1.0]), "one half-width per state component"),
    (lambda: StateDependentError(lambda x, t: 0.1 + 0.0 * x, [1.0], [-1.0]), "lo <= hi"),
    (lambda: StateDependentError(lambda x, t: jnp.log(x), [-1.0], [1.0]), "not finite"),
    (lambda: GridError(Grid([0.0], [1.0], [5]), np.full((4, 1), 0.2)), "grid.shape"),
    (lambda: GridError(Grid([0.0], [1.0], [5]), np.full((5, 1), np.nan)), "not finite"),
    (lambda: GridError(Grid([0.0], [1.0], [5]), np.full((5, 2), 0.1)), "components"),
    (lambda: GridError(Grid([0.0], [1.0], [5]), np.full((2, 5, 1), 0.1), times=[1.0, 0.5]), "increasing"),
    (lambda: RegionError([0], [[1.0, 0.5]], [[0.1], [0.2], [0.3]]), "increasing"),
    (lambda: RegionError([0], [[1.0]], [[0.1], [0.2], [0.3]]), "one box per region"),
    (lambda: RegionError([0], [[1.0]], [[0.1], [-0.2]]), "negative"),
])
def test_bad_bounds_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_grid_error_counts_the_sliver_a_snapped_edge_may_enter():
    """A box edge 5e-7 of a cell before a node is snapped onto it; the value there (steep data:
    1e6 at the node before) is 0.5 under the rule, and the sup must not miss it (nor the inf
    the dip of the mirrored data)."""
    g = Grid([0.0], [4.0], [5])
    lo, hi = np.array([[1.0 - 5e-7]]), np.array([[2.0]])
    up = GridError(g, np.array([[1e6], [0.0], [0.0], [0.0], [0.0]]))
    assert up.sup_box(lo, hi, 0, 0)[0, 0] >= 0.5
    down = GridError(g, np.array([[0.0], [1e6], [1e6], [1e6], [1e6]]))
    assert down.inf_box(lo, hi, 0, 0)[0, 0] <= 1e6 - 0.5
    # boxes whose edges lie on nodes exactly keep the exact extremes of their cells up to n 1e-6
    assert up.sup_box(np.array([[2.0]]), np.array([[3.0]]), 0, 0)[0, 0] <= 1e6 * 1e-6 * (1 + 1e-9)
