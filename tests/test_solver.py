"""Solver properties: monotone BRT, traced parameters, vmap, time-varying dynamics and BRS mode
against closed forms, bad inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import rovercore as rc
from rovercore.hj.solve import solve_values


def dubins_params(x, t, p):
    return jnp.stack([p["v"] * jnp.cos(x[2]), p["v"] * jnp.sin(x[2]), 0.0 * x[0]])


def dubins_G(x, t, p):
    return jnp.array([[0.0], [0.0], [1.0]])


GRID = rc.Grid([-3, -3, -np.pi], [3, 3, np.pi], [21, 21, 16], periodic_dims=2)
L0 = np.hypot(GRID.states()[..., 0], GRID.states()[..., 1]) - 1.0


@settings(max_examples=6, deadline=None)
@given(st.floats(0.2, 2.0), st.floats(0.1, 1.5), st.sampled_from(["low", "medium", "very_high"]))
def test_brt_values_never_increase_with_horizon(v, w, accuracy):
    dyn = rc.ControlAffineDynamics(dubins_params, dubins_G, [-w], [w], params={"v": jnp.float32(v)})
    vf = rc.solve(dyn, GRID, L0, [0.0, -0.25, -0.5, -1.0], accuracy=accuracy, progress=False)
    vals = np.asarray(vf.values)
    assert np.all(np.diff(vals, axis=0) <= 1e-6)
    assert np.all(vals[-1] <= L0 + 1e-6)


def test_new_parameter_values_do_not_recompile_and_vmap_works():
    dyn = rc.ControlAffineDynamics(dubins_params, dubins_G, [-1.0], [1.0], params={"v": jnp.float32(1.0)})
    rc.solve(dyn, GRID, L0, [0.0, -0.5], progress=False)
    n_compiled = solve_values._cache_size()
    dyn2 = rc.ControlAffineDynamics(dubins_params, dubins_G, [-0.5], [0.5], params={"v": jnp.float32(1.7)})
    vf2 = rc.solve(dyn2, GRID, L0, [0.0, -0.5], progress=False)
    assert solve_values._cache_size() == n_compiled  # same functions, new numbers: no recompile

    ham = dyn.hamiltonian(3)
    settings_ = rc.SolverSettings.with_accuracy("very_high")

    def brt_for_speed(v):
        h = ham.__class__(ham.coefficients, ham.value, ham.dissipation, params=ham.params.with_params({"v": v}),
                          time_invariant=ham.time_invariant, name=ham.name, precompute=ham.precompute)
        return solve_values(settings_, GRID, h, jnp.asarray(L0, jnp.float32), jnp.array([0.0, -0.5]))[0][-1]

    speeds = jnp.array([1.0, 1.7])
    batched = jax.vmap(brt_for_speed)(speeds)
    single = rc.solve(dyn.with_params({"v": jnp.float32(1.7)}), GRID, L0, [0.0, -0.5], progress=False)
    np.testing.assert_allclose(np.asarray(batched[1]), np.asarray(single.values[-1]), atol=1e-5)
    assert not np.allclose(np.asarray(batched[0]), np.asarray(batched[1]))
    assert vf2.values.shape == (2,) + GRID.shape


def _phased(x, t):
    # solver time t runs 0 -> -1 (times=[0, -1]): the first half of the horizon is t < -0.5.
    # Contraction x' = -x then drift x' = 1: the two flows do not commute, so the sets below
    # change if the phases are swapped, if t is read forward (t + 1) or with its sign flipped.
    return jnp.where(t < -0.5, -x, jnp.ones_like(x))


def _set_edges(vf, g):
    inside = g.axes[0][np.asarray(vf.values[-1]) <= 0]
    assert inside.size and np.all(np.diff(inside) < 1.5 * g.spacing[0]), "one interval expected"
    return inside.min(), inside.max()


def test_time_varying_dynamics_detected_and_solved():
    dyn = rc.ControlAffineDynamics(_phased, lambda x, t: 0.0 * jnp.eye(1), [-1.0], [1.0], control="min")
    assert not dyn.time_invariant(1)
    g = rc.Grid([-2], [2], [201])
    vf = rc.solve(dyn, g, np.abs(g.axes[0]) - 0.25, [0.0, -1.0], progress=False)
    # tube: reached while contracting (|x| e^-s <= 1/4, s <= 1/2) or while drifting from x e^-1/2
    # (sweeps [y, y + 1/2] from y = x e^-1/2): x in [-3/4 e^1/2, 1/4 e^1/2] = [-1.237, 0.412].
    # Phases swapped: [-0.912, 0.25]; drift all along: [-1.25, 0.25].
    lo, hi = _set_edges(vf, g)
    assert lo == pytest.approx(-0.75 * np.exp(0.5), abs=0.03)
    assert hi == pytest.approx(0.25 * np.exp(0.5), abs=0.03)


def test_brs_mode_is_the_set_reached_at_the_horizon():
    g = rc.Grid([-2], [2], [201])
    l = np.abs(g.axes[0]) - 0.25
    G0 = lambda x, t: 0.0 * jnp.eye(1)
    # constant drift x' = 1 over 1 s: the BRS is the target shifted by -1, the BRT the sweep
    drift = rc.ControlAffineDynamics(lambda x, t: jnp.ones_like(x), G0, [-1.0], [1.0], control="min")
    brs = _set_edges(rc.solve(drift, g, l, [0.0, -1.0], mode="brs", progress=False), g)
    brt = _set_edges(rc.solve(drift, g, l, [0.0, -1.0], mode="brt", progress=False), g)
    np.testing.assert_allclose(brs, (-1.25, -0.75), atol=0.03)
    np.testing.assert_allclose(brt, (-1.25, 0.25), atol=0.03)
    # time-varying: x(1) = x e^-1/2 + 1/2 in [-1/4, 1/4] <=> x in e^1/2 [-3/4, -1/4]
    # (phases swapped: [-0.912, -0.088]; drift all along: [-1.25, -0.75])
    phased = rc.ControlAffineDynamics(_phased, G0, [-1.0], [1.0], control="min")
    lo, hi = _set_edges(rc.solve(phased, g, l, [0.0, -1.0], mode="brs", progress=False), g)
    np.testing.assert_allclose((lo, hi), (-0.75 * np.exp(0.5), -0.25 * np.exp(0.5)), atol=0.03)


def test_obstacle_blocks_reach_avoid():
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-1.0], [1.0], control="min")
    g = rc.Grid([-3], [3], [301])
    x = g.axes[0]
    target = np.abs(x) - 0.2
    obstacle = 0.1 - np.abs(x - 1.0)  # > 0 on (0.9, 1.1): must be avoided
    vf = rc.solve(dyn, g, target, [0.0, -2.0], obstacle=obstacle, progress=False)
    v = np.asarray(vf.values[-1])
    assert v[np.argmin(np.abs(x - 1.5))] > 0  # behind the obstacle: cannot reach the target
    assert v[np.argmin(np.abs(x + 1.5))] <= 0  # the free side reaches it


@pytest.mark.parametrize("kwargs, match", [
    (dict(times=[0.0]), "at least 2 times"),
    (dict(times=[0.0, -1.0, -0.5]), "strictly monotone"),
    (dict(times=[0.0, np.nan]), "finite"),
    (dict(accuracy="ultra"), "accuracy must be one of"),
    (dict(mode="forward"), "mode must be"),
    (dict(initial_values=np.ones((3, 3))), "grid's shape"),
    (dict(initial_values=np.full(GRID.shape, np.nan)), "non-finite"),
    (dict(obstacle=np.ones((2,))), "grid's shape"),
])
def test_bad_inputs_raise_clear_errors(kwargs, match):
    dyn = rc.ControlAffineDynamics(dubins_params, dubins_G, [-1.0], [1.0], params={"v": jnp.float32(1.0)})
    args = dict(initial_values=L0, times=[0.0, -0.5])
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        rc.solve(dyn, GRID, args.pop("initial_values"), args.pop("times"), progress=False, **args)


def test_weno5_needs_five_nodes_and_bounds_checked():
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-1.0], [1.0])
    g = rc.Grid([0], [1], [4])
    with pytest.raises(ValueError, match="needs >= 5"):
        rc.solve(dyn, g, np.ones(4), [0, -1], progress=False)
    rc.solve(dyn, g, np.ones(4), [0, -1], accuracy="low", progress=False)
    with pytest.raises(ValueError, match="u_lo > u_hi"):
        rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [1.0], [-1.0])
    with pytest.raises(ValueError, match="finite"):
        rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-np.inf], [1.0])


def test_value_function_queries_and_save_roundtrip(tmp_path):
    dyn = rc.ControlAffineDynamics(dubins_params, dubins_G, [-1.0], [1.0], params={"v": jnp.float32(1.0)})
    vf = rc.solve(dyn, GRID, L0, [0.0, -0.5, -1.0], progress=False)
    assert vf.brt(-1.0).sum() >= vf.brt(-0.5).sum() >= vf.brt(0.0).sum()
    assert vf.volume(-1.0) == pytest.approx(vf.brt(-1.0).sum() * GRID.cell_volume)
    mid = float(vf.at(np.array([2.0, 0.0, 0.0]), -0.75))
    a, b = float(vf.at(np.array([2.0, 0.0, 0.0]), -0.5)), float(vf.at(np.array([2.0, 0.0, 0.0]), -1.0))
    assert mid == pytest.approx((a + b) / 2, abs=1e-5)
    for name in ("v.nc", "v.zarr"):
        path = vf.save(tmp_path / name)
        back = rc.value.load_value_function(path)
        np.testing.assert_array_equal(np.asarray(back.values), np.asarray(vf.values))
        assert back.grid == vf.grid and back.metadata["scheme"]["upwind"] == "weno5"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    with pytest.raises(ValueError, match="outside the saved times"):
        vf.at(np.zeros(3), -2.0)


def test_float64_on_request():
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import jax, numpy as np, jax.numpy as jnp
        jax.config.update("jax_enable_x64", True)
        import rovercore as rc
        dyn = rc.ControlAffineDynamics(lambda x, t: -x, lambda x, t: jnp.zeros((1, 0)), [], [],
                                       Gd=lambda x, t: -jnp.eye(1), d_lo=[-1.5], d_hi=[1.5])
        g = rc.Grid([-3], [3], [301])
        x = g.axes[0]
        vf = rc.solve(dyn, g, 1 - np.abs(x), [0, -0.5], dtype="float64", progress=False)
        assert vf.values.dtype == np.float64, vf.values.dtype
        ex = np.where(np.abs(x) < 1.5, -0.5 + (1.5 - np.abs(x)) * np.exp(-0.5), 1 - np.abs(x))
        assert np.abs(np.asarray(vf.values[-1]) - ex).max() < 0.01
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]
    with pytest.raises(ValueError, match="jax_enable_x64"):
        rc.solve(rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-1.0], [1.0]),
                 rc.Grid([0], [1], [11]), np.ones(11), [0, -1], dtype="float64", progress=False)


def test_max_principle_limiter_stops_the_blow_up_where_the_control_set_jumps():
    """x' = u on a periodic axis, u = -1 left of 2.5, +1 right of it, and a two-node island
    where the error leaves u anywhere in [-1, 1] (the rover MPC's turn choice near
    theta = +-pi). The exact V is l at some reachable point, so V >= min l = 0.5. WENO5
    breaks that bound at the island and the break feeds on itself; the limiter keeps it."""
    import warnings

    from rovercore.bounds.control_set import ControlSet
    from rovercore.closed_loop import closed_loop_hamiltonian
    from rovercore.verification import check_stable

    g = rc.Grid([-np.pi, 0.0], [np.pi, 1.0], [64, 8], periodic_dims=0)
    x = g.states(np.float32)[..., 0]
    lo = np.where(x < 2.5, -1.0, 1.0)
    hi = lo.copy()
    island = (x >= 2.5) & (x < 2.5 + 2 * g.spacing[0])
    lo[island], hi[island] = -1.0, 1.0
    cs = ControlSet(jnp.asarray(lo[None, ..., None], jnp.float32), jnp.asarray(hi[None, ..., None], jnp.float32),
                    jnp.zeros(1), True, "test", None)
    dyn = rc.ControlAffineDynamics(lambda s, t: 0.0 * s, lambda s, t: jnp.array([[1.0], [0.0]]), [-1.0], [1.0])
    l = 1.0 + 0.5 * np.cos(x)
    ham = closed_loop_hamiltonian(dyn, 3.0, control_set=cs, n=2)
    times = np.linspace(0, -3, 7)
    free = np.asarray(rc.solve(ham, g, l, times, accuracy="very_high", progress=False).values)
    limited = rc.solve(ham, g, l, times, accuracy="very_high", max_principle=True, progress=False)
    assert free.min() < -10  # the scheme blew up ...
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        assert not check_stable(free, l, "very_high")["stable"]  # ... and verify() would flag it
    v = np.asarray(limited.values)
    assert v.min() >= 0.5 - 1e-5 and v.max() <= l.max() + 1e-5
    assert "neighbourhood" in limited.metadata["scheme"]["max_principle"]


def test_step_count_of_a_time_varying_solve_does_not_grow_with_saved_slices():
    """The default step cap of a time-varying Hamiltonian is 1/50 of the whole span: saving
    more slices only truncates one step per interval (it was 1/50 per interval: 10x the work)."""
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-1.0], [1.0])
    ctrl = rc.AnalyticController(lambda xh: -xh, monotone=True)
    g = rc.Grid([-3], [3], [121])
    steps = {}
    for s in (2, 11):
        ver = rc.verify(dyn, ctrl, rc.GrowingBoxError([0.5]), g, lambda x: 1.0 - jnp.abs(x[0]), 1.0,
                        saved_slices=s, progress=False)
        steps[s] = ver.value.metadata["steps"]
    assert steps[2] >= 50  # the cap binds: 1 s / 50
    assert steps[11] <= steps[2] + 10, steps


# --------------------------------------------------------------------------- merged layout
def _air3d_like(params=None):
    """A 3-D pursuit-evasion loop whose G depends on the state (coefficients are node arrays)."""
    return rc.ControlAffineDynamics(
        lambda x, t: jnp.array([-2.0 + 2.0 * jnp.cos(x[2]), 2.0 * jnp.sin(x[2]), 0.0 * x[0]]),
        lambda x, t: jnp.array([[x[1]], [-x[0]], [-1.0 + 0.0 * x[0]]]), [-1.0], [1.0],
        Gd=lambda x, t: jnp.array([[0.0], [0.0], [1.0]]), d_lo=[-0.8], d_hi=[0.8], control="max",
        disturbance="min")


@pytest.mark.parametrize("upwind, shape, periodic", [
    (u, sh, per) for u in ("first_order", "eno2", "weno3", "weno5") for sh, per in (((13, 11, 13), (2,)),
                                                                                 ((11, 13, 13), (0, 1)))]
    + [("weno5", (7, 6, 5, 13), (3,))])
def test_merged_stage_is_the_grid_stage(upwind, shape, periodic):
    """One stage's dV/dt in the merged layout against the per-axis layout, for every scheme,
    periodic axes anywhere, 3 and 4 axes, failure ghosts on faces of every kind of axis, and
    rough data (so that every stencil branch and weight matters)."""
    from rovercore.hj.solve import (FailureBoundary, FixedTerms, _alpha, _dvdt, _dvdt_merged, _held_faces,
                                    _max_step, _merge_terms, _merged_layout)

    nd = len(shape)
    g = rc.Grid([-4.0, -3.0, -np.pi, -2.0][:nd], [4.0, 3.0, np.pi, 2.0][:nd], shape, periodic_dims=periodic)
    dyn = _air3d_like() if nd == 3 else _four_axes()
    ham = dyn.hamiltonian(nd)
    s = rc.SolverSettings(upwind=upwind)
    x = g.coordinates()
    c = ham.coefficients(jnp.float32(0), x, ham.params, None if ham.precompute is None else
                         ham.precompute(x, ham.params))
    a = _alpha(s, ham, c)
    lay = _merged_layout(s, g, ham, FixedTerms.every_term(c, a, _max_step(g, a, s.cfl)))
    assert lay is not None  # the test exercises the merged path
    rng = np.random.default_rng(len(shape) + len(periodic))
    v = jnp.asarray(np.hypot(x[0], x[1]) - 1.5 + 0.3 * rng.standard_normal(shape), jnp.float32)
    mask = np.zeros(shape, bool)
    mask[0], mask[:, -1], mask[..., 0] = True, True, True
    faces = _held_faces(g, FailureBoundary(jnp.asarray(mask), jnp.float32(-1.0)))
    for restrict in (False, True):
        ours = lay.to_grid(_dvdt_merged(s, g, lay, ham, *_merge_terms(lay, g, c, a), lay.to_state(v), -1.0, restrict,
                                        faces))
        ref = _dvdt(s, g, ham, c, a, v, -1.0, restrict, faces)
        np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), rtol=1e-5, atol=1e-5 * float(jnp.abs(ref).max()))
    assert np.allclose(np.asarray(lay.to_grid(lay.to_state(v))), np.asarray(v), rtol=0, atol=0)


def _four_axes():
    base = _air3d_like()
    return rc.ControlAffineDynamics(
        lambda x, t: jnp.concatenate([base.f0(x[:3], t), jnp.array([jnp.sin(x[3]) + 0.3 * x[0]])]),
        lambda x, t: jnp.concatenate([base.G(x[:3], t), jnp.zeros((1, 1))]), [-1.0], [1.0])


@pytest.mark.parametrize("accuracy, shape, periodic, mode", [
    ("very_high", (13, 11, 13), (2,), "brt"), ("medium", (11, 13, 13), (0, 1), "brs")])
def test_merged_layout_gives_the_grid_layouts_answer(accuracy, shape, periodic, mode):
    """Whole solves (the loop, saved slices, obstacle, failure ghosts, BRT and BRS): the merged
    layout (chosen automatically) reproduces the per-axis layout."""
    from rovercore.hj.solve import FailureBoundary, FixedTerms, _alpha, _max_step, _merged_layout

    nd = len(shape)
    lo = [-4.0, -3.0, -np.pi, -2.0][:nd]
    hi = [4.0, 3.0, np.pi, 2.0][:nd]
    dyn = _air3d_like() if nd == 3 else _four_axes()
    g = rc.Grid(lo, hi, shape, periodic_dims=periodic)
    xs = g.states()
    l = np.hypot(xs[..., 0], xs[..., 1]) - 1.5
    obstacle = 0.7 - np.hypot(xs[..., 0] - 2.5, xs[..., 1] + 1.0)
    mask = np.zeros(shape, bool)
    mask[0], mask[:, -1], mask[..., 0] = True, True, True  # failure beyond these faces (bounded axes)
    fb = FailureBoundary(jnp.asarray(mask), jnp.float32(-1.0))
    vals, used = {}, None
    for layout in ("auto", "grid"):
        s = rc.SolverSettings.with_accuracy(accuracy, mode=mode, layout=layout)
        vf = rc.solve(dyn, g, l, [0.0, -0.4, -0.8], settings=s, obstacle=obstacle, failure_boundary=fb,
                      progress=False)
        vals[layout] = np.asarray(vf.values)
        if layout == "auto":
            ham = dyn.hamiltonian(nd)
            x = g.coordinates()
            pre = None if ham.precompute is None else ham.precompute(x, ham.params)
            c = ham.coefficients(jnp.float32(0), x, ham.params, pre)
            a = _alpha(s, ham, c)
            used = _merged_layout(s, g, ham, FixedTerms.every_term(c, a, _max_step(g, a, s.cfl)))
    assert used is not None  # the test exercises the merged path
    a, b = vals["auto"], vals["grid"]
    assert np.isfinite(a).all()
    assert np.abs(a - b).max() <= 1e-5 * (1.0 + np.abs(b).max())
    assert ((a <= 0) == (b <= 0)).all()


def test_merged_layout_only_where_it_applies():
    """The grid's layout where the merged one would not pay (a last axis of 8k nodes) or could
    misread the coefficients (a (*grid, k) leaf on a cubic grid, a time-varying Hamiltonian)."""
    from rovercore.hj.solve import FixedTerms, _merged_layout

    s = rc.SolverSettings()
    ham = rc.hj.Hamiltonian(lambda t, x, p, pre: {"a": x[0]}, lambda c, p, prm: c["a"] * p[0],
                            lambda c, prm: (jnp.abs(c["a"]), 0.0, 0.0), time_invariant=True)

    def layout(shape, coeffs, settings=s, invariant=True):
        g = rc.Grid([0.0] * 3, [1.0] * 3, shape)
        c = {k: jnp.broadcast_to(jnp.float32(1.0), v) for k, v in coeffs(g.shape).items()}
        alpha = (jnp.ones(g.shape), 0.0, 0.0)
        fixed = FixedTerms.every_term(c, alpha, 0.1) if invariant else FixedTerms.state_only(None)
        return _merged_layout(settings, g, ham, fixed)

    assert layout((9, 9, 13), lambda sh: {"a": sh}) is not None
    assert layout((9, 9, 16), lambda sh: {"a": sh}) is None  # no remainder to save
    assert layout((13, 13, 13), lambda sh: {"a": sh + (13,)}) is None  # (*grid, k) or (k, *grid)?
    assert layout((9, 9, 13), lambda sh: {"a": sh[1:]}) is None  # broadcast along an axis
    assert layout((9, 9, 13), lambda sh: {"a": sh}, invariant=False) is None
    assert layout((9, 9, 13), lambda sh: {"a": sh}, settings=rc.SolverSettings(layout="grid")) is None
    assert layout((9, 9, 13), lambda sh: {"a": sh}, settings=rc.SolverSettings(max_principle=True)) is None
    with pytest.raises(ValueError, match="layout"):
        rc.SolverSettings(layout="merged").validate(rc.Grid([0.0] * 3, [1.0] * 3, (9, 9, 13)))
