"""Control sets between sample times, their provenance and labels, bad inputs, and closed
loops through verify() (disturbance, two controls, delayed growth, callable bounds) against
dense sampling and worst-case ODE references. Small problems, not the case studies."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import rovercore as rc
from rovercore.bounds.control_set import StaleControlSet, from_arrays, to_arrays


def bump(t):
    """A bound whose middle box lies outside both end boxes on [0, 1] (component 0) and
    one that grows (component 1)."""
    return jnp.stack([0.05 + 0.3 * jnp.sin(jnp.pi * t), 0.05 + 0.2 * t])


def _controllers():
    tg = rc.Grid([-2.0, -2.0], [2.0, 2.0], [17, 17])
    xs = tg.states(np.float32)
    table = np.sin(2.0 * xs[..., 0]) * np.cos(1.5 * xs[..., 1])
    rng = np.random.default_rng(3)
    W1, b1 = rng.normal(size=(6, 2)), rng.normal(size=6)
    W2, b2 = rng.normal(size=(1, 6)), rng.normal(size=1)
    net = rc.MLPController([(W1, b1), (W2, b2)], ("tanh", "identity"), 2)
    return {
        "monotone": rc.AnalyticController(lambda x: jnp.tanh(0.8 * x[0] - 0.5 * x[1]), monotone=True, name="tanh"),
        "non-monotone": rc.AnalyticController(lambda x: jnp.sin(3.0 * x[0]) * x[1], name="sin"),
        "table": rc.TabulatedController(tg, table),
        "mlp": net,
    }


@pytest.mark.parametrize("kind", ["monotone", "non-monotone", "table", "mlp"])
def test_set_contains_the_range_at_instants_between_slices(kind):
    ctrl = _controllers()[kind]
    grid = rc.Grid([-1.0, -1.0], [1.0, 1.0], [9, 9])
    times = np.array([0.0, 0.5, 1.0])
    cs = rc.control_set(ctrl, bump, grid, times, progress=False)
    assert not cs.exact
    x = grid.states(np.float32).reshape(-1, 2)
    rng = np.random.default_rng(0)
    f = jax.jit(lambda s: ctrl(s, out_of_bounds="nan")) if kind == "table" else jax.jit(lambda s: ctrl(s))
    corners = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], float)
    for t in [0.17, 0.25, 0.43, 0.5, 0.61, 0.75, 0.93, 1.0]:  # between and at slice times
        eb = np.asarray(bump(t), float)
        lo, hi = (np.asarray(a).reshape(-1, 1) for a in cs.at(t))
        offs = np.concatenate([corners, rng.uniform(-1, 1, (60, 2))]) * eb
        for o in offs:
            u = np.asarray(f(jnp.asarray(x + o, jnp.float32))).reshape(-1, 1)
            assert np.all(u >= lo - 1e-5) and np.all(u <= hi + 1e-5), (kind, t, o)


def test_old_union_of_end_slices_misses_the_middle():
    """The negative control of the test above: the union of the slices at the ends (the old
    reading) does not contain the range at t = 0.5 with a single interval [0, 1]."""
    ctrl = rc.AnalyticController(lambda x: x[0], monotone=True)
    grid = rc.Grid([-1.0, -1.0], [1.0, 1.0], [5, 5])
    ends = rc.control_set(ctrl, bump, grid, [0.0, 1.0], progress=False)
    assert float(np.asarray(ends.hi[0]).max() - 1.0) == pytest.approx(0.35, abs=1e-4)  # 0.05 + 0.3 sin(pi/2)
    at0 = rc.control_set(ctrl, lambda t: bump(0.0) + 0 * t, grid, [0.0, 1.0], progress=False)
    assert float(np.asarray(at0.hi[0]).max() - 1.0) < 0.06


def test_growing_bound_with_a_late_start_keeps_the_range():
    ctrl = rc.AnalyticController(lambda x: jnp.tanh(2.0 * x[0]), monotone=True)
    grid = rc.Grid([-1.0], [1.0], [41])
    err = rc.GrowingBoxError([0.5], start=0.3)
    times = np.linspace(0.0, 1.0, 6)
    cs = rc.control_set(ctrl, err, grid, times, progress=False)
    x = grid.axes[0][:, None]
    for t in [0.1, 0.35, 0.5, 0.77, 0.99]:
        lo, hi = (np.asarray(a) for a in cs.at(t))
        eb = np.asarray(err(t), float)
        for s in np.linspace(-1, 1, 21):
            u = np.asarray(ctrl(jnp.asarray(x + s * eb, jnp.float32)))
            assert np.all(u >= lo - 1e-6) and np.all(u <= hi + 1e-6)
    # before the start the box is a point: the slice is the law itself, exactly
    assert np.allclose(np.asarray(cs.at(0.1)[0]), np.asarray(ctrl(jnp.asarray(x, jnp.float32))), atol=1e-6)
    assert not cs.exact and "sup of the bound" in cs.method


def _integrator(m=1, lim=5.0, Gd=None, d=None):
    G = (lambda x, t: jnp.eye(1)) if m == 1 else (lambda x, t: jnp.eye(2))
    kw = {} if Gd is None else dict(Gd=Gd, d_lo=[-d], d_hi=[d])
    return rc.ControlAffineDynamics(lambda x, t: 0.0 * x, G, [-lim] * m, [lim] * m, **kw)


def _fail(s):
    return 1.0 - jnp.abs(s[0])


def test_control_set_times_must_span_the_horizon():
    ctrl = rc.AnalyticController(lambda x: -x[0], monotone=False)
    grid = rc.Grid([-2.0], [2.0], [41])
    err = rc.GrowingBoxError([0.2])
    with pytest.raises(ValueError, match="reach the horizon"):
        rc.verify(_integrator(), ctrl, err, grid, _fail, 1.0, control_set_times=[0.0, 0.5], progress=False)
    with pytest.raises(ValueError, match="start at 0"):
        rc.verify(_integrator(), ctrl, err, grid, _fail, 1.0, control_set_times=[0.2, 1.0], progress=False)
    short = rc.control_set(ctrl, err, grid, [0.0, 0.5], dynamics=_integrator(), progress=False)
    with pytest.raises(ValueError, match="horizon"):
        rc.verify(_integrator(), ctrl, err, grid, _fail, 1.0, control_set=short, progress=False)
    late = rc.control_set(ctrl, err, grid, [0.1, 1.0], dynamics=_integrator(), progress=False)
    with pytest.raises(ValueError, match="start at 0"):
        rc.verify(_integrator(), ctrl, err, grid, _fail, 1.0, control_set=late, progress=False)
    one = rc.control_set(ctrl, err, grid, [0.0], dynamics=_integrator(), progress=False)
    with pytest.raises(ValueError, match="time-varying"):
        rc.verify(_integrator(), ctrl, err, grid, _fail, 1.0, control_set=one, progress=False)


def test_given_set_must_match_its_provenance():
    ctrl = rc.AnalyticController(lambda x, p: -p[0] * x[0], params=jnp.asarray([1.0]), name="gain")
    grid = rc.Grid([-2.0], [2.0], [41])
    dyn = _integrator()
    err = rc.BoxError([0.2])
    cs = rc.control_set(ctrl, err, grid, dynamics=dyn, progress=False)
    ok = rc.verify(dyn, ctrl, err, grid, _fail, 0.5, control_set=cs, progress=False)
    assert not ok.exact  # interval inclusion
    cases = {
        "error": dict(error=rc.BoxError([0.3])),
        "grid lo": dict(grid=rc.Grid([-2.5], [1.5], [41])),
        "periodic": dict(grid=rc.Grid([-2.0], [2.0], [41], periodic_dims=[0])),
        "controller": dict(controller=ctrl.with_params(jnp.asarray([2.0]))),
        "control limits": dict(dynamics=_integrator(lim=1.0)),
    }
    for field_name, change in cases.items():
        kw = dict(dynamics=dyn, controller=ctrl, error=err, grid=grid)
        kw.update(change)
        with pytest.raises(ValueError, match=field_name):
            rc.verify(kw["dynamics"], kw["controller"], kw["error"], kw["grid"], _fail, 0.5, control_set=cs,
                      progress=False)
    other_law = rc.AnalyticController(lambda x, p: -p[0] * x[0] ** 3, params=jnp.asarray([1.0]), name="gain")
    with pytest.raises(ValueError, match="controller"):
        rc.verify(dyn, other_law, err, grid, _fail, 0.5, control_set=cs, progress=False)
    # a table of other numbers on the same grid
    tg = rc.Grid([-3.0], [3.0], [31])
    t1 = rc.TabulatedController(tg, -tg.axes[0])
    t2 = rc.TabulatedController(tg, -0.9 * tg.axes[0])
    cs1 = rc.control_set(t1, err, grid, dynamics=dyn, progress=False)
    with pytest.raises(ValueError, match="controller"):
        rc.verify(dyn, t2, err, grid, _fail, 0.5, control_set=cs1, progress=False)
    # a network's set is accepted for the same network, refused for other weights
    net = _controllers()["mlp"]
    g2 = rc.Grid([-1.0, -1.0], [1.0, 1.0], [9, 9])
    dyn2 = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.array([[1.0], [0.0]]), [-5.0], [5.0])
    err2 = rc.BoxError([0.1, 0.1])
    ncs = rc.control_set(net, err2, g2, dynamics=dyn2, progress=False)
    rc.verify(dyn2, net, err2, g2, _fail, 0.2, control_set=ncs, progress=False)
    rc.verify(dyn2, net, err2, g2, _fail, 0.2, control_set=from_arrays(to_arrays(ncs)), progress=False)
    other = rc.MLPController([(np.asarray(W) * 1.01, b) for W, b in net.weights], net.activations, 2)
    with pytest.raises(ValueError, match="controller"):
        rc.verify(dyn2, other, err2, g2, _fail, 0.2, control_set=ncs, progress=False)
    # a growing bound of another rate, same type
    g1 = rc.control_set(ctrl, rc.GrowingBoxError([0.2]), grid, [0.0, 0.5], dynamics=dyn, progress=False)
    with pytest.raises(ValueError, match="error"):
        rc.verify(dyn, ctrl, rc.GrowingBoxError([0.3]), grid, _fail, 0.5, control_set=g1, progress=False)


def test_stored_sets_carry_the_format_and_the_provenance():
    ctrl = rc.AnalyticController(lambda x: -x[0], monotone=True)
    grid = rc.Grid([-2.0], [2.0], [21])
    cs = rc.control_set(ctrl, rc.GrowingBoxError([0.2]), grid, [0.0, 0.5, 1.0], progress=False)
    arrays = to_arrays(rc.ControlSet(cs.lo, cs.hi, cs.times, cs.exact, cs.method, None, cs.built_for))
    back = from_arrays(arrays)
    assert back.built_for == cs.built_for and json.loads(back.built_for)["times"] == [0.0, 0.5, 1.0]
    meta = json.loads(str(arrays["meta"]))
    del meta["format"]
    with pytest.raises(StaleControlSet, match="recompute"):
        from_arrays(dict(arrays, meta=np.asarray(json.dumps(meta))))


def test_stale_cache_file_is_recomputed(tmp_path):
    from rovercore.cases import cache

    ctrl = rc.AnalyticController(lambda x: -x[0], monotone=True)
    grid = rc.Grid([-2.0], [2.0], [21])
    cs = rc.control_set(ctrl, rc.BoxError([0.1]), grid, progress=False)
    plain = rc.ControlSet(cs.lo, cs.hi, cs.times, cs.exact, cs.method, None, cs.built_for)
    arrays = to_arrays(plain)
    meta = json.loads(str(arrays["meta"]))
    del meta["format"]
    cache.save_npz(dict(arrays, meta=np.asarray(json.dumps(meta))), str(tmp_path / "cs-k.npz"))
    calls = []

    def compute():
        calls.append(1)
        return plain

    got, hit = cache.cached(str(tmp_path), "cs", "k", compute, lambda c, p: cache.save_npz(to_arrays(c), p),
                            lambda p: from_arrays(np.load(p, allow_pickle=False)))
    assert calls == [1] and not hit
    again, hit = cache.cached(str(tmp_path), "cs", "k", compute, lambda c, p: cache.save_npz(to_arrays(c), p),
                              lambda p: from_arrays(np.load(p, allow_pickle=False)))
    assert hit and calls == [1] and again.built_for == plain.built_for


def test_falsely_declared_monotone_law_is_not_exact():
    law = lambda x: -x[0] + 0.8 * jnp.sin(4.0 * x[0])  # not monotone
    liar = rc.AnalyticController(law, monotone=True, name="liar")
    honest = rc.AnalyticController(law, monotone=False, name="liar")
    grid = rc.Grid([-3.0], [3.0], [121])
    err = rc.BoxError([0.4])
    with pytest.warns(UserWarning, match="declared monotone"):
        ver = rc.verify(_integrator(), liar, err, grid, _fail, 1.0, progress=False)
    assert not ver.exact and "interval" in ver.description["method"]
    ref = rc.verify(_integrator(), honest, err, grid, _fail, 1.0, progress=False)
    assert np.array_equal(np.asarray(ver.brt()), np.asarray(ref.brt()))
    with pytest.warns(UserWarning, match="declared monotone"):
        cs = rc.control_set(liar, err, grid, progress=False)
    assert not cs.exact and "refuted" in cs.method
    # a truly monotone law is exact, with the caveat in words
    good = rc.verify(_integrator(), rc.AnalyticController(lambda x: -x[0], monotone=True), err, grid, _fail, 1.0,
                     progress=False)
    assert good.exact and "not proven" in good.description["method"]


def test_bad_controllers_are_refused():
    grid = rc.Grid([-1.0, -1.0], [1.0, 1.0], [9, 9])
    dyn1 = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.array([[1.0], [0.0]]), [-1.0], [1.0])
    two = rc.AnalyticController(lambda x: jnp.stack([-x[0], -x[1]]), monotone=True)
    with pytest.raises(ValueError, match="2 control"):
        rc.verify(dyn1, two, rc.BoxError([0.1, 0.1]), grid, _fail, 0.5, progress=False)
    with pytest.raises(ValueError, match="2 control"):
        rc.control_set(two, rc.BoxError([0.1, 0.1]), grid, dynamics=dyn1, progress=False)
    reads_z = rc.AnalyticController(lambda x: -x[0] - x[2], monotone=True)
    with pytest.raises(ValueError, match="state component the grid lacks"):
        rc.verify(dyn1, reads_z, rc.BoxError([0.1, 0.1]), grid, _fail, 0.5, progress=False)
    with pytest.raises(ValueError, match="state component the grid lacks"):
        rc.control_set(reads_z, rc.BoxError([0.1, 0.1]), grid, progress=False)


# ------------------------------------------------- closed loops against worst-case references
K = 1.0


def worst_case_value(x0, T, ebar, delta=0.0):
    """x' = -K (x + e) + d, |e| <= ebar(t), |d| <= delta, l = 1 - |x|: the outward push is
    the worst, |x|' = -K |x| + K ebar(t) + delta, and V(x0) = 1 - max over [0, T] of |x|."""
    out = []
    for a in np.abs(np.asarray(x0, float)):
        sol = solve_ivp(lambda t, y: -K * y + K * float(ebar(t)) + delta, (0.0, T), [a], rtol=1e-10, atol=1e-12,
                        dense_output=True, max_step=0.01)
        out.append(1.0 - sol.y[0].max())
    return np.asarray(out)


def _compare(ver, grid, ref_fn, tol):
    x = grid.axes[0]
    band = np.abs(x) <= 1.5
    v = np.asarray(ver.value.values[-1])
    if v.ndim > 1:  # second axis: take the line y = 0
        v = v[:, v.shape[1] // 2]
    ref = ref_fn(x[band])
    return float(np.abs(v[band] - ref).max()), v[band], ref


@pytest.mark.parametrize("case", ["disturbance", "growing-start", "callable"])
def test_closed_loop_matches_the_worst_case_reference(case):
    T = 1.0
    grid = rc.Grid([-2.5], [2.5], [126])
    ctrl = rc.AnalyticController(lambda x: -K * x[0], monotone=True)
    if case == "disturbance":
        dyn = _integrator(Gd=lambda x, t: jnp.eye(1), d=0.3)
        err, eb, delta = rc.BoxError([0.2]), (lambda t: 0.2), 0.3
    elif case == "growing-start":
        dyn = _integrator()
        err, eb, delta = rc.GrowingBoxError([1.5], start=0.3), (lambda t: 1.5 * max(t - 0.3, 0.0)), 0.0
    else:
        dyn = _integrator()
        err, eb, delta = (lambda t: jnp.atleast_1d(0.05 + 0.6 * jnp.sin(jnp.pi * t))), \
            (lambda t: 0.05 + 0.6 * np.sin(np.pi * t)), 0.0
    ver = rc.verify(dyn, ctrl, err, grid, _fail, T, progress=False)
    assert ver.exact  # corners at the exact time, scalar control
    worst, v, ref = _compare(ver, grid, lambda x: worst_case_value(x, T, eb, delta), 0.02)
    assert worst < 0.02, worst
    # through a control set of time slices: conservative, and below the exact value
    cs_ver = rc.verify(dyn, ctrl, err, grid, _fail, T, method="control_set", control_set_times=np.linspace(0, T, 11),
                       progress=False)
    if case != "disturbance":
        assert not cs_ver.exact
    w2, v2, _ = _compare(cs_ver, grid, lambda x: worst_case_value(x, T, eb, delta), 0.02)
    assert np.all(v2 <= ref + 0.01)


def test_two_controls_match_the_product_of_one_dimensional_references():
    T = 1.0
    grid = rc.Grid([-2.0, -2.0], [2.0, 2.0], [61, 61])
    dyn = _integrator(m=2)
    ctrl = rc.AnalyticController(lambda x: jnp.stack([-K * x[0], -K * x[1]]), monotone=True)
    err = rc.BoxError([0.2, 0.4])
    fail = lambda s: jnp.minimum(1.0 - jnp.abs(s[0]), 1.0 - jnp.abs(s[1]))
    ver = rc.verify(dyn, ctrl, err, grid, fail, T, progress=False)
    assert not ver.exact  # a box of two controls: the Hamiltonian's min is a bound
    x = grid.axes[0]
    band = np.abs(x) <= 1.3
    vx = worst_case_value(x[band], T, lambda t: 0.2)
    vy = worst_case_value(x[band], T, lambda t: 0.4)
    ref = np.minimum(vx[:, None], vy[None, :])
    v = np.asarray(ver.value.values[-1])[np.ix_(band, band)]
    # independent components: the box is the exact range set, so the bound is tight
    assert float(np.abs(v - ref).max()) < 0.03


def test_max_safe_scale_with_a_callable_bound_and_a_monotone_law():
    """A callable bound is traced through the compiled solve (its scale a traced field) and
    gives the scale of the equal BoxError; x' = -(x + e) from x0 = 0.5 under the outward
    error |e| <= s 0.2 reaches |x|(1) = e + (0.5 - e) / exp(1), safe while that is < 1."""
    dyn = _integrator()
    ctrl = rc.AnalyticController(lambda x: -x[0], monotone=True)
    g = rc.Grid([-2.5], [2.5], [101])
    a = rc.max_safe_scale(dyn, ctrl, lambda t: jnp.atleast_1d(0.2 + 0.0 * t), g, _fail, 1.0, [0.5], tol=1e-2)
    b = rc.max_safe_scale(dyn, ctrl, rc.BoxError([0.2]), g, _fail, 1.0, [0.5], tol=1e-2)
    assert a["scale"] == pytest.approx(b["scale"], rel=2e-2)
    e_crit = (1.0 - 0.5 / np.e) / (1.0 - 1.0 / np.e)
    assert a["scale"] == pytest.approx(e_crit / 0.2, rel=0.05)
