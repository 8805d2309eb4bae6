"""The closed-loop layer: verify() on closed forms, exact Hamiltonians, budgets, I/O."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore.cases import taxinet
from rovercore.closed_loop import closed_loop_hamiltonian
from test_closed_forms import scalar_loop_exact


def integrator():
    return rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-100.0], [100.0])


def linear_law(k=1.0):
    return rc.AnalyticController(lambda xh: -k * xh, monotone=True, name="u = -k x_hat")


@pytest.mark.parametrize("n, tol", [(151, 0.02), (601, 0.005)])
def test_scalar_loop_through_verify(n, tol):
    g = rc.Grid([-3], [3], [n])
    ver = rc.verify(integrator(), linear_law(), rc.BoxError([1.5]), g, lambda x: 1.0 - jnp.abs(x[0]), 1.0,
                    progress=False)
    exact = scalar_loop_exact(g.axes[0], 1.0)
    v = np.asarray(ver.value.values[-1])
    assert np.abs(v - exact).max() < tol
    assert ver.exact and "exact" in ver.description["answer"]
    # BRT {|x| >= max(0, ebar - (ebar - c) e^{kT})} = {|x| >= 0.1408} for k = T = 1, ebar = 1.5, c = 1
    edge = 1.5 - 0.5 * np.e
    x = g.axes[0]
    dx = g.spacing[0]
    brt = ver.brt(0.0)
    assert brt[np.abs(x) >= edge + 2 * dx].all() and not brt[np.abs(x) <= edge - 2 * dx].any()


def test_taxiing_corner_hamiltonian_equals_brute_force():
    cfg = taxinet.TaxiNetConfig(grid=(11, 5, 11))
    dyn, ctrl, grid, _, _ = taxinet.problem(cfg)
    ebar = np.array([2.0, 0.0, 0.08])
    ham = closed_loop_hamiltonian(dyn, 20.0, controller=ctrl, error=rc.BoxError(ebar), n=3)
    rng = np.random.default_rng(1)
    xs = rng.uniform(grid.lo, grid.hi, (64, 3)).astype(np.float32)
    ps = rng.standard_normal((64, 3)).astype(np.float32)
    x = tuple(jnp.asarray(xs[:, i]) for i in range(3))
    pre = ham.precompute(x, ham.params)
    c = ham.coefficients(0.0, x, ham.params, pre)
    H = np.asarray(ham.value(c, tuple(jnp.asarray(ps[:, i]) for i in range(3)), ham.params))
    e1 = np.linspace(-ebar[0], ebar[0], 201)
    e2 = np.linspace(-ebar[2], ebar[2], 201)
    E1, E2 = np.meshgrid(e1, e2)
    a, b = cfg.gains
    for k in range(64):
        px, py, th = xs[k]
        u = np.tan(a * (px + E1) + b * (th + E2))
        brute = (ps[k, 0] * 5 * np.sin(th) + ps[k, 1] * 5 * np.cos(th) + ps[k, 2] * u).min()
        assert H[k] == pytest.approx(brute, abs=1e-4 * (1 + abs(brute)))


def test_verify_saves_and_loads(tmp_path):
    g = rc.Grid([-3], [3], [61])
    ver = rc.verify(integrator(), linear_law(), rc.BoxError([0.5]), g, lambda x: 1.0 - jnp.abs(x[0]), 1.0,
                    times=[0.0, 0.5], progress=False)
    for name in ("ver.nc", "ver.zarr"):
        back = rc.load(ver.save(tmp_path / name))
        assert back.exact == ver.exact and back.horizon == 1.0
        assert float(back.at(np.array([0.3]), 0.5)) == pytest.approx(float(ver.at(np.array([0.3]), 0.5)))
        assert back.description["error"] == {"type": "BoxError", "bound": [0.5]}


def test_max_safe_scale_brackets_the_verdict():
    g = rc.Grid([-3], [3], [121])
    fail = lambda x: 1.0 - jnp.abs(x[0])
    # closed form: with x0 = 0 the loop stays in |x| <= ebar (1 - e^{-kt}); safe iff ebar (1 - e^{-T}) < 1
    res = rc.max_safe_scale(integrator(), linear_law(), rc.BoxError([1.0]), g, fail, 1.0, np.array([0.0]))
    expected = 1.0 / (1.0 - np.exp(-1.0))
    assert res["scale"] == pytest.approx(expected, rel=0.03)
    lo, hi = res["bracket"]
    assert res["value_x0"][0] > 0 >= res["value_x0"][1] and hi - lo <= 2e-3 * hi


@pytest.mark.parametrize("kwargs, match", [
    (dict(horizon=0.0), "horizon must be a positive"),
    (dict(horizon=-1.0), "horizon must be a positive"),
    (dict(error=rc.BoxError([0.1, 0.1])), "has shape"),
    (dict(failure=np.ones(5)), "grid's shape"),
    (dict(times=[2.0]), r"must lie in \[0, horizon\]"),
])
def test_verify_bad_inputs(kwargs, match):
    g = rc.Grid([-3], [3], [31])
    args = dict(error=rc.BoxError([0.5]), failure=lambda x: 1.0 - jnp.abs(x[0]), horizon=1.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        rc.verify(integrator(), linear_law(), args.pop("error"), g, args.pop("failure"), args.pop("horizon"),
                  progress=False, **args)


def test_error_bound_validation():
    with pytest.raises(ValueError, match=">= 0"):
        rc.BoxError([-1.0])
    with pytest.raises(ValueError, match="finite"):
        rc.GrowingBoxError([np.nan])
    s = rc.ErrorSamples(np.array([[1.0, -2.0], [-3.0, 0.5], [0.2, 0.1], [0.0, 4.0]]))
    np.testing.assert_allclose(s.bound(0.5), [0.2, 0.5])
    np.testing.assert_allclose(s.bound(1.0), [3.0, 4.0])
    with pytest.raises(ValueError, match="coverage"):
        s.bound(0.0)
    with pytest.raises(ValueError, match="non-finite"):
        rc.ErrorSamples(np.array([[np.nan, 1.0]]))
    # joint: the fraction of samples inside the scaled box is at least the coverage
    rng = np.random.default_rng(0)
    big = rc.ErrorSamples(rng.standard_normal((2000, 2)))
    b = big.bound(0.9, joint=True)
    assert np.mean(np.all(np.abs(big.errors) <= b, axis=1)) >= 0.9


def test_counterexample_really_fails():
    # u = -k x_hat, k = 1, ebar = 1.5 > c = 1: from x0 = 0 the error drives |x| to 1.5 (1 - e^{-t})
    g = rc.Grid([-3], [3], [121])
    fail = lambda x: 1.0 - jnp.abs(x[0])
    ver = rc.verify(integrator(), linear_law(), rc.BoxError([1.5]), g, fail, 2.0, progress=False)
    ce = ver.counterexample(np.array([0.0]))
    assert ce is not None and ce.collided and ce.min_l <= 0
    assert np.all(np.abs(ce.e) <= 1.5 + 1e-6)  # float32 bound
    safe = rc.verify(integrator(), linear_law(), rc.BoxError([0.5]), g, fail, 2.0, progress=False)
    assert safe.is_safe(np.array([0.0]))
    assert safe.counterexample(np.array([0.0])) is None


def test_scalar_loop_with_tabulated_controller():
    # the table of u = -x on a grid wider than the verification grid by the error margin
    tg = rc.Grid([-4.6], [4.6], [921])
    table = rc.TabulatedController(tg, -tg.axes[0])
    g = rc.Grid([-3], [3], [601])
    ver = rc.verify(integrator(), table, rc.BoxError([1.5]), g, lambda x: 1.0 - jnp.abs(x[0]), 1.0,
                    progress=False)
    assert not ver.exact and "conservative" in ver.description["answer"]
    exact = scalar_loop_exact(g.axes[0], 1.0)
    assert np.abs(np.asarray(ver.value.values[-1]) - exact).max() < 0.005
    with pytest.raises(ValueError, match="leaves the table's domain"):
        rc.verify(integrator(), table, rc.BoxError([1.7]), g, lambda x: 1.0 - jnp.abs(x[0]), 1.0,
                  progress=False)


def test_tabulated_counterexample_uses_provenance():
    # a non-monotone table: u = -x + 0.8 sin(6 x); the corners need not be the worst errors
    tg = rc.Grid([-4.0], [4.0], [801])
    table = rc.TabulatedController(tg, -tg.axes[0] + 0.8 * np.sin(6 * tg.axes[0]))
    g = rc.Grid([-2.5], [2.5], [251])
    fail = lambda x: 1.0 - jnp.abs(x[0])
    ver = rc.verify(integrator(), table, rc.BoxError([1.2]), g, fail, 2.0, progress=False)
    inside = [x for x in np.linspace(-0.9, 0.9, 19) if not ver.is_safe(np.array([x]))]
    assert inside, "the test needs BRT states inside the safe set"
    found = [ver.counterexample(np.array([x])) for x in inside]
    assert sum(c is not None for c in found) >= len(inside) // 2
    for c in found:
        if c is not None:
            assert c.min_l <= 0 and np.all(np.abs(c.e) <= 1.2 + 1e-6)  # float32 bound


def test_interval_inclusion_is_sound_for_non_monotone_laws():
    from rovercore.interval import interval_bounds

    fns = [lambda x: jnp.tan(0.3 * x[0] - 0.5 * x[1]), lambda x: jnp.sin(x[0]) * x[1] + jnp.cos(2 * x[1]),
           lambda x: jnp.clip(-x[0] + 0.8 * jnp.sin(6 * x[0]), -1, 1) + x[1] ** 2,
           lambda x: jnp.where(x[0] > 0, x[1], -x[1]),
           lambda x: jnp.tanh(jnp.array([[1.0, 2.0], [3.0, -1.0]]) @ x).sum(),
           lambda x: jnp.abs(x[0] - x[1]) / (2 + x[0] ** 2)]
    rng = np.random.default_rng(0)
    for f in fns:
        for _ in range(15):
            c, w = rng.uniform(-2, 2, 2), rng.uniform(0, 1, 2)
            lo, hi = interval_bounds(f, jnp.asarray(c - w, jnp.float32), jnp.asarray(c + w, jnp.float32))
            ys = np.asarray(jax.vmap(f)(jnp.asarray(c + w * rng.uniform(-1, 1, (400, 2)), jnp.float32)))
            assert ys.min() >= float(lo) and ys.max() <= float(hi)
    with pytest.raises(ValueError, match="no interval rule"):
        interval_bounds(lambda x: jax.lax.top_k(x, 1)[0][0], jnp.zeros(2), jnp.ones(2))


def test_non_monotone_analytic_law_is_verified_conservatively():
    ctrl = rc.AnalyticController(lambda xh: -xh + 0.3 * jnp.sin(4 * xh), monotone=False)
    g = rc.Grid([-3], [3], [241])
    fail = lambda x: 1.0 - jnp.abs(x[0])
    ver = rc.verify(integrator(), ctrl, rc.BoxError([0.4]), g, fail, 1.0, progress=False)
    assert not ver.exact and "interval" in ver.description["method"]
    # the conservative BRT contains what the adversary proves unsafe
    from rovercore import falsify

    states = g.states()[::8]
    adv = falsify.adversarial(integrator(), ctrl, rc.BoxError([0.4]), fail, states, 1.0, iterations=30,
                              progress=False)
    assert falsify.soundness_report(ver, adv)["falsified_outside_brt"] == 0


def test_control_set_helpers_and_monotone_check():
    g = rc.Grid([-1, -1], [1, 1], [5, 5])
    ctrl = rc.AnalyticController(lambda xh: jnp.stack([xh[0] + xh[1], -2 * xh[0]]), monotone=True)
    cs = rc.control_set(ctrl, rc.BoxError([0.1, 0.2]), g)
    assert not cs.exact  # two controls: a box of ranges is conservative
    corners = np.asarray(cs.corners())
    assert corners.shape == (4, 5, 5, 2)
    c = np.ones((5, 5, 2))
    np.testing.assert_allclose(np.asarray(cs.support(c)), corners.sum(-1).min(0), atol=1e-6)
    bent = rc.AnalyticController(lambda xh: jnp.sin(3 * xh[0]), monotone=True)
    with pytest.warns(UserWarning, match="declared monotone"):
        assert not bent.check_monotone([0.5, 0.0], [1.0, 0.0])
    assert ctrl.check_monotone([0.0, 0.0], [0.5, 0.5])


def test_control_set_arrays_round_trip_and_refusals():
    from rovercore.bounds.control_set import from_arrays, to_arrays

    g = rc.Grid([-1.0], [1.0], [9])
    lo = jnp.asarray(np.linspace(-1, 0, 18, dtype=np.float32).reshape(2, 9, 1))
    cs = rc.ControlSet(lo, lo + 0.5, jnp.asarray([0.0, 1.0]), exact=False, method="cells",
                       provenance={"stats": {"cells": np.int64(9), "tight": np.float32(0.25)}})
    back = from_arrays(to_arrays(cs))
    np.testing.assert_array_equal(np.asarray(back.lo), np.asarray(cs.lo))
    np.testing.assert_array_equal(np.asarray(back.hi), np.asarray(cs.hi))
    np.testing.assert_array_equal(np.asarray(back.times), np.asarray(cs.times))
    assert (back.exact, back.method, back.provenance) == (False, "cells", {"stats": {"cells": 9, "tight": 0.25}})
    # a table's provenance holds the table itself: recompute instead of storing
    table = rc.TabulatedController(g, -g.axes[0])
    with pytest.raises(TypeError, match="recompute table control sets"):
        to_arrays(rc.control_set(table, rc.BoxError([0.1]), rc.Grid([-0.5], [0.5], [5])))
    bad = dict(to_arrays(cs), hi=np.asarray(cs.lo) - 1.0)
    with pytest.raises(ValueError, match="lo > hi"):
        from_arrays(bad)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        from_arrays(dict(to_arrays(cs), times=np.zeros(3)))


def test_max_safe_scale_with_a_table_matches_the_analytic_law():
    tg = rc.Grid([-6.0], [6.0], [1201])
    table = rc.TabulatedController(tg, -tg.axes[0])
    g = rc.Grid([-3], [3], [121])
    fail = lambda x: 1.0 - jnp.abs(x[0])
    res = rc.max_safe_scale(integrator(), table, rc.BoxError([1.0]), g, fail, 1.0, np.array([0.0]), tol=5e-3)
    assert res["scale"] == pytest.approx(1.0 / (1.0 - np.exp(-1.0)), rel=0.04)


def test_check_stable_refuses_nan_and_flags_blow_ups():
    import warnings as _w

    from rovercore.verification import check_stable

    l = np.linspace(-1.0, 2.0, 50)
    assert check_stable(np.stack([l, l - 0.5]), l, "very_high")["stable"]
    with pytest.raises(FloatingPointError, match="non-finite"):
        check_stable(np.stack([l, np.where(l > 1, np.nan, l)]), l, "very_high")
    with _w.catch_warnings(record=True) as rec:
        _w.simplefilter("always")
        out = check_stable(np.stack([l, l - 1e4]), l, "medium")
    assert not out["stable"] and out["min_value"] < -1e3 and any("unstable" in str(r.message) for r in rec)
