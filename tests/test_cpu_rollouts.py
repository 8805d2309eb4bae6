"""The numba Monte Carlo kernel against an independent float64 NumPy model of the same loop.

The loop (contract of issue 26): e_k constant over piece k and admissible over all of it,
u = clip(pi(x(t) + e_k)) at every RK4 stage, one RK4 step per piece, the last piece ending
at the horizon, l checked at the piece ends. The reference below is written from that
definition (its own counter hash, interpolant, Dubins slope and RK4), not from the kernel's
or falsify's helpers. The kernel is compiled once per process; the tests share its runs.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore import falsify, perception
from rovercore.cases.rover import mc_kernel
from rovercore.falsify.backends import choose_kernel, registered_kernels
from rovercore.falsify.monte_carlo import _stream, _uniform_pm1
from rovercore.failure_sets import Discs
from rovercore.systems import dubins_car

DISCS = Discs(((3.0, 1.0, 0.8), (5.5, -1.0, 0.5), (7.0, 1.5, 0.6)))
GRID = rc.Grid([-1.0, -4.0, -np.pi], [11.0, 4.0, np.pi], [49, 33, 24], periodic_dims=2)


def problem():
    """A steering table on a coarse Dubins grid: turn away from the nearest disc, plus ripples
    (a non-monotone, non-smooth controller like an MPC table)."""
    X, Y, T = np.meshgrid(*[np.asarray(c) for c in GRID.axes], indexing="ij")
    table = np.clip(np.sin(2.0 * X) * np.cos(1.5 * Y) + 0.8 * np.sin(T - 0.3 * Y), -1.2, 1.2)
    ctrl = rc.TabulatedController(GRID, table.astype(np.float32))
    return dubins_car(), ctrl, rc.GrowingBoxError([0.1, 0.1, 0.02])


def random_table(seed):
    """Random node values (a rough law, clipped by the car's |w| <= 1 where they exceed it)."""
    rng = np.random.default_rng(seed)
    return rc.TabulatedController(GRID, rng.uniform(-1.3, 1.3, GRID.shape).astype(np.float32))


def states(n, seed=0):
    rng = np.random.default_rng(seed)
    x = np.stack([rng.uniform(0.0, 10.0, n), rng.uniform(-3.0, 3.0, n), rng.uniform(-np.pi, np.pi, n)], -1)
    return x[np.asarray(jax.vmap(DISCS)(jnp.asarray(x, jnp.float32))) > 0].astype(np.float32)


# ------------------------------------------------------------------ the independent reference
def _mix(h):
    """Wellons' lowbias32 on uint32 (the documented mix of falsify's counter stream)."""
    h = h.astype(np.uint32)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h


def ref_uniforms(seed, sids, js, K):
    """(R, K, 3) uniforms on [-1, 1): word (base + 3 k + i) of the stream of (seed, sid, j)."""
    with np.errstate(over="ignore"):
        base = _mix(np.uint32(seed) * np.uint32(0x9E3779B9) + np.asarray(sids).astype(np.uint32))
        base = _mix(base ^ (np.asarray(js).astype(np.uint32) * np.uint32(0x85EBCA6B)))
        words = base[:, None, None] + (3 * np.arange(K, dtype=np.uint32))[None, :, None] \
            + np.arange(3, dtype=np.uint32)[None, None, :]
        return (_mix(words) >> np.uint32(8)).astype(np.float64) / 2.0 ** 23 - 1.0


def ref_table(ctrl, xh):
    """Multilinear interpolant of the table at estimates xh (R, 3), float64, periodic in theta;
    also whether x and y lie in the table's domain."""
    tab = np.asarray(ctrl.table, np.float64)[..., 0]
    lo, hi, h, shape = np.asarray(GRID.lo), np.asarray(GRID.hi), np.asarray(GRID.spacing), GRID.shape
    inside = np.all((xh[:, :2] >= lo[:2]) & (xh[:, :2] <= hi[:2]), axis=1)
    pos = (xh - lo) / h
    i0 = np.floor(pos).astype(int)
    i0[:, 0] = np.clip(i0[:, 0], 0, shape[0] - 2)
    i0[:, 1] = np.clip(i0[:, 1], 0, shape[1] - 2)
    f = pos - i0
    out = np.zeros(len(xh))
    for corner in np.ndindex(2, 2, 2):
        idx = i0 + np.asarray(corner)
        wgt = np.prod(np.where(np.asarray(corner) == 1, f, 1.0 - f), axis=1)
        out += wgt * tab[idx[:, 0], idx[:, 1], idx[:, 2] % shape[2]]
    return out, inside


def ref_minima(ctrl, x0, sids, js, seed, ebar, dts, v=1.0, w_max=1.0):
    """min over the piece ends of l, per rollout, of the loop of the module docstring (a rollout
    whose estimate leaves the table's x-y domain at a stage stops counting from that piece on);
    the largest position step over the piece length (the speed the speed bound assumes); and
    which rollouts kept counting to the end."""
    x = np.asarray(x0, np.float64).copy()
    e = ref_uniforms(seed, sids, js, len(dts)) * ebar[None]
    c = np.asarray(DISCS.discs)
    l = lambda p: np.min(np.hypot(p[:, None, 0] - c[:, 0], p[:, None, 1] - c[:, 1]) - c[:, 2], axis=1)
    m, alive, speed = l(x), np.ones(len(x), bool), 0.0
    for k, h in enumerate(dts):
        def slope(y):
            w, inside = ref_table(ctrl, y + e[:, k])
            alive[:] &= inside
            return np.stack([v * np.cos(y[:, 2]), v * np.sin(y[:, 2]), np.clip(w, -w_max, w_max)], 1)

        k1 = slope(x)
        k2 = slope(x + 0.5 * h * k1)
        k3 = slope(x + 0.5 * h * k2)
        k4 = slope(x + h * k3)
        x_new = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        speed = max(speed, float(np.max(np.hypot(*(x_new - x)[:, :2].T)) / h))
        x = x_new
        m = np.where(alive, np.minimum(m, l(x)), m)
    return m, speed, alive


# ------------------------------------------------------------------ shared kernel runs
@functools.lru_cache(maxsize=None)
def random_case(seed):
    """A random table, states, a random admissible schedule and a short last piece, the kernel's
    minima on it (no stop) and the reference's."""
    rng = np.random.default_rng(100 + seed)
    ctrl = random_table(seed)
    # and a few heading out of the table's domain (x > 11 m) within the horizon
    edge = np.stack([rng.uniform(10.2, 10.6, 4), rng.uniform(-3.0, 3.0, 4), rng.uniform(-0.3, 0.3, 4)], -1)
    x0 = np.concatenate([states(40, seed=10 + seed), edge.astype(np.float32)])
    S, N, K = len(x0), 4, 120
    sids, js = np.repeat(np.arange(S), N) + 7 * seed, np.tile(np.arange(N), S) + 3
    ebar = rng.uniform(0.0, 1.0, (K, 3)) * [0.2, 0.2, 0.1]
    dts = np.full(K, 0.01)
    dts[-1] = rng.uniform(0.001, 0.009)  # a horizon that is no whole number of pieces
    mk = mc_kernel.minima(dubins_car(), ctrl, DISCS, x0[sids - 7 * seed], sids, js, seed, ebar, dts,
                             speed_bound=False)
    mr, speed, alive = ref_minima(ctrl, x0[sids - 7 * seed], sids, js, seed, ebar, dts)
    return mk, mr, speed, alive


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_is_the_loop_with_the_control_at_every_stage(seed):
    mk, mr, speed, alive = random_case(seed)
    assert np.all(np.isfinite(mk)) and np.all(np.isfinite(mr))
    # float64 both ways; only rounding (and the order of operations) differs
    np.testing.assert_allclose(mk, mr, atol=1e-10, rtol=0)
    assert 0 < (~alive).sum() < len(alive)  # rollouts that leave the table are covered too
    assert 0 < (mr <= 0).sum() < len(mr)  # collisions and safe rollouts alike
    assert speed <= 1.0 + 1e-12  # each piece moves the position by at most v dt (the speed bound's premise)


def test_the_reference_would_see_a_held_control():
    """The comparison can fail: the zero-order hold (u fixed over the piece at its start), or
    the last piece taken at full length, differs from the kernel by far more than the tolerance."""
    mk, _, _, _ = random_case(0)
    rng = np.random.default_rng(100)
    edge = np.stack([rng.uniform(10.2, 10.6, 4), rng.uniform(-3.0, 3.0, 4), rng.uniform(-0.3, 0.3, 4)], -1)
    ctrl, x0 = random_table(0), np.concatenate([states(40, seed=10), edge.astype(np.float32)])
    S, N, K = len(x0), 4, 120
    sids, js = np.repeat(np.arange(S), N), np.tile(np.arange(N), S) + 3
    ebar = rng.uniform(0.0, 1.0, (K, 3)) * [0.2, 0.2, 0.1]
    dts = np.full(K, 0.01)
    dts[-1] = rng.uniform(0.001, 0.009)
    full_last, _, _ = ref_minima(ctrl, x0[sids], sids, js, 0, ebar, np.full(K, 0.01))
    assert np.max(np.abs(full_last - mk)) > 1e-5
    again = mc_kernel.minima(dubins_car(), ctrl, DISCS, x0[sids], sids, js, 0, ebar, dts, speed_bound=False)
    np.testing.assert_array_equal(again, mk)  # the same problem rebuilt here: the same rollouts
    x = x0[sids].astype(np.float64)
    e = ref_uniforms(0, sids, js, K) * ebar[None]
    c = np.asarray(DISCS.discs)
    l = lambda p: np.min(np.hypot(p[:, None, 0] - c[:, 0], p[:, None, 1] - c[:, 1]) - c[:, 2], axis=1)
    m, alive = l(x), np.ones(len(x), bool)
    for k, h in enumerate(dts):  # zero-order hold: w from the piece's start, the exact arc
        w, inside = ref_table(ctrl, x + e[:, k])
        alive &= inside
        w = np.clip(w, -1.0, 1.0)
        x = x + np.stack([np.where(np.abs(w) > 1e-12, (np.sin(x[:, 2] + w * h) - np.sin(x[:, 2])) / np.where(
            np.abs(w) > 1e-12, w, 1.0), h * np.cos(x[:, 2])), np.where(np.abs(w) > 1e-12, (np.cos(x[:, 2]) - np.cos(
                x[:, 2] + w * h)) / np.where(np.abs(w) > 1e-12, w, 1.0), h * np.sin(x[:, 2])), w * h], 1)
        m = np.where(alive, np.minimum(m, l(x)), m)
    assert np.max(np.abs(m - mk)) > 1e-5


def test_the_stream_is_falsify_s():
    """The reference's counter stream is the JAX path's (so the kernel's errors are falsify's)."""
    sids, js = np.array([0, 5, 123456]), np.array([0, 9, 77])
    ref = ref_uniforms(3, sids, js, 6)
    jx = np.stack([np.stack([np.asarray(_uniform_pm1(_stream(3, s, j), k, 3)) for k in range(6)])
                   for s, j in zip(sids, js)])
    np.testing.assert_array_equal(ref, jx)


def test_speed_bound_stops_without_changing_which_rollouts_fail():
    dyn, ctrl, err = problem()
    x0 = states(120, seed=1)
    S, N, K, dt = len(x0), 32, 400, 0.01
    sids, js = np.repeat(np.arange(S), N), np.tile(np.arange(N), S)
    eb = np.stack([perception.error_inf(err, k * dt, (k + 1) * dt, 3) for k in range(K)])
    full = mc_kernel.minima(dyn, ctrl, DISCS, x0[sids], sids, js, 0, eb, dt, speed_bound=False)
    stop = mc_kernel.minima(dyn, ctrl, DISCS, x0[sids], sids, js, 0, eb, dt, speed_bound=True)
    assert np.array_equal(full <= 0, stop <= 0)
    assert 0 < (full <= 0).sum() < len(full)
    assert np.all(stop >= full)  # the minimum up to the stop
    # a stopped rollout could not have reached a disc: it really stayed clear
    assert np.all(full[stop > 0] > 0)
    assert (stop > full).any()  # it did stop some
    # a last piece shorter than dt: the time left is the pieces' lengths
    dts = np.full(K, dt)
    dts[-1] = 0.004
    f2 = mc_kernel.minima(dyn, ctrl, DISCS, x0[sids], sids, js, 0, eb, dts, speed_bound=False)
    s2 = mc_kernel.minima(dyn, ctrl, DISCS, x0[sids], sids, js, 0, eb, dts, speed_bound=True)
    assert np.array_equal(f2 <= 0, s2 <= 0) and np.all(s2 >= f2)


def _ebar_closed_form(rate, start, t0):
    """inf over a piece [t0, t1] of rate * max(t - start, 0): its value at t0 (nondecreasing)."""
    return np.asarray(rate, float) * max(t0 - start, 0.0)


# the Monte Carlo runs of the falsifier tests: a horizon of no whole number of pieces, an error
# that starts growing at 0.3 s; shared settings, so the compiled programs are shared too
MC_T, MC_ERR, MC_START = 2.345, rc.GrowingBoxError([0.1, 0.1, 0.02], start=0.3), 0.3


@functools.lru_cache(maxsize=None)
def mc_runs():
    dyn, ctrl, _ = problem()
    x0 = states(60, seed=2)
    kw = dict(samples=30, progress=False, index_offset=11)
    a = falsify.monte_carlo(dyn, ctrl, MC_ERR, DISCS, x0, MC_T, backend="jax", **kw)
    b = falsify.monte_carlo(dyn, ctrl, MC_ERR, DISCS, x0, MC_T, backend="numba", **kw)
    c = falsify.monte_carlo(dyn, ctrl, MC_ERR, DISCS, x0, MC_T, backend="auto", speed_bound=False, **kw)
    return x0, a, b, c


def test_monte_carlo_error_schedule_is_admissible_over_each_piece():
    """The signals monte_carlo reports lie in the bound's inf over each piece, computed here in
    closed form (not by the helper that makes the signals), the last piece ending at T; and
    they use the box (not a much smaller one)."""
    x0, a, b, _ = mc_runs()
    dt = 0.01
    K = 235  # 2.345 s: 234 pieces of 0.01 s and a last one of 0.005 s
    t0 = np.arange(K) * dt
    bound = np.stack([_ebar_closed_form(MC_ERR.rate, MC_START, t) for t in t0])
    for r in (a, b):
        assert r.errors.shape == (len(x0), K, 3)
        # float32 signals: within one float32 rounding of the bound
        assert np.all(np.abs(r.errors) <= bound[None] * (1 + 1e-6) + 1e-12)
        assert np.all(r.errors[:, t0 <= MC_START] == 0)  # no error before the growth starts
        late = t0 > 0.5
        assert np.max(np.abs(r.errors[:, late]) / bound[None, late]) > 0.99
    # the perception.error_inf the caller uses agrees with the closed form, the short last piece included
    ends = np.minimum(t0 + dt, MC_T)
    np.testing.assert_allclose([perception.error_inf(MC_ERR, t, e, 3) for t, e in zip(t0, ends)], bound, rtol=1e-6,
                               atol=1e-9)


def test_monte_carlo_backends_agree_and_signals_replay():
    x0, a, b, c = mc_runs()
    dyn, ctrl, _ = problem()
    assert "jax" in a.method and "numba" in b.method and "speed-bound" in b.method and "numba" in c.method
    assert set(a.snapshots) == set(b.snapshots) == {10, 30}
    for k in a.snapshots:
        assert np.array_equal(a.snapshots[k] <= 0, b.snapshots[k] <= 0), k
        assert np.array_equal(a.snapshots[k] <= 0, c.snapshots[k] <= 0), k
    assert 5 < a.falsified.sum() < len(x0)
    # without the stop the numba minima are the JAX path's (same samples, same closed loop)
    assert np.max(np.abs(a.min_l - c.min_l)) < 2e-3
    # the reported minimum is the saved signal's, on the shared float32 closed loop
    m = jax.vmap(lambda x, e: falsify.simulate(dyn, ctrl, DISCS, x, e, 0.01, horizon=MC_T)[0])(
        jnp.asarray(x0), jnp.asarray(b.errors))
    assert np.max(np.abs(np.asarray(m) - b.min_l)) < 1e-5


def test_backend_choice_and_errors():
    dyn, ctrl, err = problem()
    x0 = states(4)
    plain = lambda x: DISCS(x)  # a function, not a typed set: no geometry to use
    r = falsify.monte_carlo(dyn, ctrl, err, plain, x0, 0.1, samples=3, progress=False)
    assert "jax" in r.method  # auto falls back
    with pytest.raises(ValueError, match="Discs"):
        falsify.monte_carlo(dyn, ctrl, err, plain, x0, 0.5, samples=3, progress=False, backend="numba")
    with pytest.raises(ValueError, match="smaller dt"):
        falsify.monte_carlo(dyn, ctrl, err, DISCS, x0, 1.0, samples=3, dt=0.2, progress=False, backend="numba")
    with pytest.raises(ValueError, match="backend must be"):
        falsify.monte_carlo(dyn, ctrl, err, DISCS, x0, 0.5, samples=3, progress=False, backend="gpu")
    eb = np.full((10, 3), 0.01)
    ids = np.arange(len(x0))
    bad = x0.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        mc_kernel.minima(dyn, ctrl, DISCS, bad, ids, ids, 0, eb, 0.01)
    with pytest.raises(ValueError, match="one row per rollout"):
        mc_kernel.minima(dyn, ctrl, DISCS, x0, ids[:-1], ids, 0, eb, 0.01)
    with pytest.raises(ValueError, match=">= 0"):
        mc_kernel.minima(dyn, ctrl, DISCS, x0, ids, ids, 0, -eb, 0.01)
    with pytest.raises(ValueError, match="one length per piece"):
        mc_kernel.minima(dyn, ctrl, DISCS, x0, ids, ids, 0, eb, np.full(9, 0.01))
    with pytest.raises(ValueError, match="> 0"):
        mc_kernel.minima(dyn, ctrl, DISCS, x0, ids, ids, 0, eb, np.r_[np.full(9, 0.01), 0.0])
    with pytest.raises(ValueError, match="smaller dt"):
        mc_kernel.minima(dyn, ctrl, DISCS, x0, ids, ids, 0, eb, np.r_[np.full(9, 0.01), 0.2])
    g2 = rc.Grid([-1.0, -4.0, -np.pi], [11.0, 4.0, np.pi], [9, 9, 8])  # theta not periodic
    ctrl2 = rc.TabulatedController(g2, np.zeros(g2.shape, np.float32))
    assert "periodic" in mc_kernel.unsupported_reason(dyn, ctrl2, DISCS, 0.01)
    assert "Dubins" in mc_kernel.unsupported_reason(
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
    dyn, ctrl, _ = problem()
    x0 = states(40, seed=3)
    one = falsify.monte_carlo(dyn, ctrl, MC_ERR, DISCS, x0, MC_T, samples=30, progress=False, backend="numba")
    parts = falsify.in_batches("monte_carlo", dyn, ctrl, MC_ERR, DISCS, x0, MC_T, states_per_unit=7,
                               scheduler="inprocess", progress=False, samples=30, backend="numba")
    np.testing.assert_array_equal(one.min_l, parts.min_l)
    np.testing.assert_array_equal(one.errors, parts.errors)
    assert set(one.snapshots) == set(parts.snapshots) == {10, 30}
    for k in one.snapshots:
        np.testing.assert_array_equal(one.snapshots[k], parts.snapshots[k])
    assert parts.method == one.method and "numba" in parts.method


def test_the_kernel_is_registered_and_chosen_by_what_it_supports():
    """Importing the rover package registers the numba kernel; "auto" picks it for the rover's
    kind of problem and not for another, and its protocol attributes are the ones monte_carlo reads."""
    dyn, ctrl, _ = problem()
    kernel = mc_kernel.KERNEL
    assert kernel in registered_kernels() and kernel.name == "numba" and kernel.lanes == mc_kernel.LANES
    assert "numba" in kernel.description
    assert kernel.unsupported_reason(dyn, ctrl, DISCS, 0.01) is None
    assert choose_kernel("numba", dyn, ctrl, DISCS, 0.01) is kernel
    assert choose_kernel("auto", dyn, ctrl, DISCS, 0.01) is (kernel if kernel.available() else None)
    assert choose_kernel("jax", dyn, ctrl, DISCS, 0.01) is None
    plain = lambda x: DISCS(x)
    assert choose_kernel("auto", dyn, ctrl, plain, 0.01) is None
    # a system with the car's equations but not built by systems.dubins_car is not recognised
    look_alike = rc.ControlAffineDynamics(lambda x, t, p: jnp.stack([p["v"] * jnp.cos(x[2]), p["v"] * jnp.sin(x[2]),
                                                                      0 * x[0]]),
                                          lambda x, t, p: jnp.array([[0.0], [0.0], [1.0]]), [-1.0], [1.0],
                                          params={"v": jnp.float32(1.0)})
    assert "Dubins" in kernel.unsupported_reason(look_alike, ctrl, DISCS, 0.01)
    with pytest.raises(ValueError, match="Dubins"):
        choose_kernel("numba", look_alike, ctrl, DISCS, 0.01)
    # the analytic law of the table is not a table: the kernel says so
    law = rc.AnalyticController(lambda xh: jnp.sin(xh[:1]))
    assert "TabulatedController" in kernel.unsupported_reason(dyn, law, DISCS, 0.01)
