"""The numba Monte Carlo kernel against the JAX closed loop it stands in for on CPUs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore import cpu_rollouts, falsify
from rovercore.failure_sets import Discs
from rovercore.systems import dubins_car

DISCS = Discs(((3.0, 1.0, 0.8), (5.5, -1.0, 0.5), (7.0, 1.5, 0.6)))


def problem(dt=0.01):
    """A steering table on a coarse Dubins grid: turn away from the nearest disc, plus ripples
    (a non-monotone, non-smooth controller like an MPC table)."""
    grid = rc.Grid([-1.0, -4.0, -np.pi], [11.0, 4.0, np.pi], [49, 33, 24], periodic_dims=2)
    X, Y, T = np.meshgrid(*[np.asarray(c) for c in grid.axes], indexing="ij")
    table = np.clip(np.sin(2.0 * X) * np.cos(1.5 * Y) + 0.8 * np.sin(T - 0.3 * Y), -1.2, 1.2)
    ctrl = rc.TabulatedController(grid, table.astype(np.float32))
    return dubins_car(), ctrl, rc.GrowingBoxError([0.1, 0.1, 0.02])


def states(n, seed=0):
    rng = np.random.default_rng(seed)
    x = np.stack([rng.uniform(0.0, 10.0, n), rng.uniform(-3.0, 3.0, n), rng.uniform(-np.pi, np.pi, n)], -1)
    return x[np.asarray(jax.vmap(DISCS)(jnp.asarray(x, jnp.float32))) > 0].astype(np.float32)


def jax_minima(dyn, ctrl, err, x, sids, js, K, dt, seed=0):
    """The JAX path's per-rollout minimum (falsify.simulate on the hashed signal)."""
    eb = falsify._ebar_schedule(err, K, dt, 3)
    sig = lambda sid, j: jax.vmap(lambda k: falsify._uniform_pm1(falsify._stream(seed, sid, j), k, 3))(jnp.arange(K)) * eb
    one = lambda x0, sid, j: falsify.simulate(dyn, ctrl, DISCS, x0, sig(sid, j), dt)[0]
    return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(x), jnp.asarray(sids), jnp.asarray(js))), np.asarray(eb)


def test_kernel_rollouts_match_the_jax_closed_loop():
    dyn, ctrl, err = problem()
    x0 = states(60)
    S, N, K, dt = len(x0), 16, 300, 0.01
    sids, js = np.repeat(np.arange(S), N) + 5, np.tile(np.arange(N), S) + 3
    mj, eb = jax_minima(dyn, ctrl, err, x0[sids - 5], sids, js, K, dt)
    mk = cpu_rollouts.minima(dyn, ctrl, DISCS, x0[sids - 5], sids, js, 0, eb, dt, speed_bound=False)
    # some rollouts leave the table's domain (the JAX path is NaN from there on and keeps its
    # minimum so far; the kernel stops counting): the same minima either way
    assert np.all(np.isfinite(mj)) and np.all(np.isfinite(mk))
    assert np.max(np.abs(mj - mk)) < 2e-3  # float32 vs float64 along 300 steps of a switching law
    assert np.array_equal(mj[np.abs(mj) > 2e-3] <= 0, mk[np.abs(mj) > 2e-3] <= 0)
    assert (mj <= 0).sum() > 20  # the check covers collisions, not only safe rollouts
    # another seed is another stream
    mk2 = cpu_rollouts.minima(dyn, ctrl, DISCS, x0[sids - 5], sids, js, 1, eb, dt, speed_bound=False)
    assert not np.allclose(mk, mk2)


def test_speed_bound_stops_without_changing_which_rollouts_fail():
    dyn, ctrl, err = problem()
    x0 = states(200, seed=1)
    S, N, K, dt = len(x0), 32, 500, 0.01
    sids, js = np.repeat(np.arange(S), N), np.tile(np.arange(N), S)
    eb = np.asarray(falsify._ebar_schedule(err, K, dt, 3), np.float64)
    full = cpu_rollouts.minima(dyn, ctrl, DISCS, x0[sids], sids, js, 0, eb, dt, speed_bound=False)
    stop = cpu_rollouts.minima(dyn, ctrl, DISCS, x0[sids], sids, js, 0, eb, dt, speed_bound=True)
    assert np.array_equal(full <= 0, stop <= 0)
    assert np.all(stop >= full)  # the minimum up to the stop
    # a stopped rollout could not have reached a disc: it really stayed clear
    assert np.all(full[stop > 0] > 0)
    assert (stop > full).any()  # it did stop some


def test_monte_carlo_backends_agree_and_signals_replay():
    dyn, ctrl, err = problem()
    x0 = states(120, seed=2)
    kw = dict(samples=120, progress=False, index_offset=11)
    a = falsify.monte_carlo(dyn, ctrl, err, DISCS, x0, 4.0, backend="jax", **kw)
    b = falsify.monte_carlo(dyn, ctrl, err, DISCS, x0, 4.0, backend="numba", **kw)
    c = falsify.monte_carlo(dyn, ctrl, err, DISCS, x0, 4.0, backend="auto", speed_bound=False, **kw)
    assert "jax" in a.method and "numba" in b.method and "speed-bound" in b.method and "numba" in c.method
    assert set(a.snapshots) == set(b.snapshots) == {10, 100, 120}
    for k in a.snapshots:
        assert np.array_equal(a.snapshots[k] <= 0, b.snapshots[k] <= 0), k
        assert np.array_equal(a.snapshots[k] <= 0, c.snapshots[k] <= 0), k
    assert 5 < a.falsified.sum() < len(x0)
    # the reported minimum is the saved signal's, on the shared float32 closed loop
    m = jax.vmap(lambda x, e: falsify.simulate(dyn, ctrl, DISCS, x, e, 0.01)[0])(jnp.asarray(x0), jnp.asarray(b.errors))
    assert np.max(np.abs(np.asarray(m) - b.min_l)) < 1e-5
    assert np.all(np.abs(b.errors) <= np.asarray(falsify._ebar_schedule(err, 400, 0.01, 3))[None] + 1e-7)
    # without the stop the numba minima are the JAX path's (same samples, same closed loop)
    assert np.max(np.abs(a.min_l - c.min_l)) < 2e-3


def test_backend_choice_and_errors():
    dyn, ctrl, err = problem()
    x0 = states(4)
    plain = lambda x: DISCS(x)  # a function, not a typed set: no geometry to use
    r = falsify.monte_carlo(dyn, ctrl, err, plain, x0, 0.5, samples=3, progress=False)
    assert "jax" in r.method  # auto falls back
    with pytest.raises(ValueError, match="Discs"):
        falsify.monte_carlo(dyn, ctrl, err, plain, x0, 0.5, samples=3, progress=False, backend="numba")
    with pytest.raises(ValueError, match="smaller dt"):
        falsify.monte_carlo(dyn, ctrl, err, DISCS, x0, 1.0, samples=3, dt=0.2, progress=False, backend="numba")
    with pytest.raises(ValueError, match="backend must be"):
        falsify.monte_carlo(dyn, ctrl, err, DISCS, x0, 0.5, samples=3, progress=False, backend="gpu")
    eb = np.full((10, 3), 0.01)
    bad = x0.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        cpu_rollouts.minima(dyn, ctrl, DISCS, bad, np.arange(len(x0)), np.arange(len(x0)), 0, eb, 0.01)
    with pytest.raises(ValueError, match="one row per rollout"):
        cpu_rollouts.minima(dyn, ctrl, DISCS, x0, np.arange(len(x0) - 1), np.arange(len(x0)), 0, eb, 0.01)
    with pytest.raises(ValueError, match=">= 0"):
        cpu_rollouts.minima(dyn, ctrl, DISCS, x0, np.arange(len(x0)), np.arange(len(x0)), 0, -eb, 0.01)
    g2 = rc.Grid([-1.0, -4.0, -np.pi], [11.0, 4.0, np.pi], [9, 9, 8])  # theta not periodic
    ctrl2 = rc.TabulatedController(g2, np.zeros(g2.shape, np.float32))
    assert "periodic" in cpu_rollouts.unsupported_reason(dyn, ctrl2, DISCS, 0.01)
    assert "Dubins" in cpu_rollouts.unsupported_reason(
        rc.ControlAffineDynamics(lambda x, t: 0 * x, lambda x, t: jnp.ones((3, 1)), [-1.0], [1.0]), ctrl, DISCS, 0.01)


@pytest.mark.parametrize("bad, match", [(((1.0, 2.0),), "c_x, c_y, r"), (((1.0, 2.0, 0.0),), "radii"),
                                        (((np.nan, 2.0, 1.0),), "non-finite"), ((), "non-empty")])
def test_discs_validate(bad, match):
    with pytest.raises(ValueError, match=match):
        Discs(bad)


def test_discs_is_the_signed_distance():
    d = Discs(((0.0, 0.0, 1.0), (4.0, 0.0, 0.5)))
    assert float(d(jnp.asarray([3.0, 0.0, 0.2]))) == pytest.approx(0.5)
    assert float(d(jnp.asarray([0.0, 0.5, 0.0]))) == pytest.approx(-0.5)
    assert d == Discs([[0, 0, 1], [4, 0, 0.5]]) and hash(d) == hash(Discs([[0, 0, 1], [4, 0, 0.5]]))


def test_kernel_batches_of_states_equal_one_call():
    """The kernel keys its stream by the global state index too: in_batches units (as on Dask)
    reproduce one call, snapshots included."""
    dyn, ctrl, err = problem()
    x0 = states(40, seed=3)
    one = falsify.monte_carlo(dyn, ctrl, err, DISCS, x0, 3.0, samples=40, progress=False, backend="numba")
    parts = falsify.in_batches("monte_carlo", dyn, ctrl, err, DISCS, x0, 3.0, states_per_unit=7, scheduler="inprocess",
                               progress=False, samples=40, backend="numba")
    np.testing.assert_array_equal(one.min_l, parts.min_l)
    np.testing.assert_array_equal(one.errors, parts.errors)
    assert set(one.snapshots) == set(parts.snapshots) == {10, 40}
    for k in one.snapshots:
        np.testing.assert_array_equal(one.snapshots[k], parts.snapshots[k])
    assert parts.method == one.method and "numba" in parts.method
