"""The falsifiers' and rollouts' loop is the continuous loop verify() analyses, and every
witness is real: checked by closed forms, scipy's solve_ivp and dense sampling of the error
bound, on small problems that are not the case studies."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import rovercore as rc
from rovercore import dynamics as dynmod
from rovercore import falsify
from rovercore import perception as errors
from rovercore.rollout import counterexample, rollout


def test_piece_schedule_ends_at_the_horizon_with_the_stated_slack():
    s = dynmod.piece_schedule(5.0, 0.01)
    assert s.K == 500 and s.times[-1] == 5.0 and s.lengths[-1] == pytest.approx(0.01)
    s = dynmod.piece_schedule(1.0, 0.3)  # 0, 0.3, 0.6, 0.9: the last piece 0.1 s
    assert s.K == 4 and s.ends[-1] == 1.0 and s.lengths[-1] == pytest.approx(0.1)
    assert np.allclose(s.starts, [0.0, 0.3, 0.6, 0.9]) and np.allclose(s.starts + s.lengths, s.ends)
    with pytest.raises(ValueError, match="finite and > 0"):
        dynmod.piece_schedule(1.0, 0.0)


# ------------------------------------------------------------------ forward time
def _early_drift():
    """x' = a(t) + u with a(t) = 2 (1 - t / 0.4) on [0, 0.4], 0 after; a law with u = 0 in
    [-1, 1] whatever the estimate: x(t) = x0 + 0.4 for t >= 0.4 (reading t = 0 throughout,
    x(1) = x0 + 2)."""
    f0 = lambda x, t: jnp.ones(1) * 2.0 * jnp.maximum(1.0 - t / 0.4, 0.0)
    dyn = rc.ControlAffineDynamics(f0, lambda x, t: jnp.eye(1), [-1.0], [1.0])
    ctrl = rc.AnalyticController(lambda xh: 0.0 * xh, monotone=True)
    fail = lambda x: 1.0 - x[0]
    return dyn, ctrl, fail


def test_rollouts_and_falsifiers_see_forward_time():
    dyn, ctrl, fail = _early_drift()
    err = rc.BoxError([0.2])
    r = rollout(dyn, ctrl, err, fail, np.array([0.1]), 1.0, policy="zero", dt=0.02)
    np.testing.assert_allclose(r.x[-1], [0.5], atol=1e-5)  # RK4 integrates the linear drift exactly
    assert r.times[-1] == 1.0 and r.x.shape == (51, 1) and r.u.shape == (50, 1)
    # x0 = 0.5 peaks at 0.9 (safe); x0 = 0.65 reaches 1.05 (fails); at t = 0 throughout both would fail
    states = np.array([[0.5], [0.65]])
    mc = falsify.monte_carlo(dyn, ctrl, err, fail, states, 1.0, samples=5, dt=0.02, progress=False)
    adv = falsify.adversarial(dyn, ctrl, err, fail, states, 1.0, iterations=3, starts=1, dt=0.02, progress=False)
    for res in (mc, adv):
        np.testing.assert_array_equal(res.falsified, [False, True])
        np.testing.assert_allclose(res.min_l, [0.1, -0.05], atol=1e-5)
        np.testing.assert_allclose(res.replay_min_l[1], -0.05, atol=1e-7)  # x0 in float32


# ------------------------------------------------------------------ zero-order hold
def _stiff_loop():
    """x' = clip(-25 (x + e), -100, 100), |e| <= 0.1, l = 1 - |x|: the continuous loop keeps
    |x| <= max(|x0|, 0.1) (x relaxes towards -e), so every |x0| < 1 is safe. Held over a
    piece of 0.1 s (25 * 0.1 = 2.5 > 2) the control overshoots and the hold diverges."""
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-100.0], [100.0])
    ctrl = rc.AnalyticController(lambda xh: -25.0 * xh, monotone=True)
    fail = lambda x: 1.0 - jnp.abs(x[0])
    return dyn, ctrl, fail, rc.BoxError([0.1])


def test_a_held_control_falsifies_a_safe_state_the_loop_and_the_replay_do_not():
    dyn, ctrl, fail, err = _stiff_loop()
    x0, dt, T = 0.5, 0.1, 2.0
    # the zero-order hold under e = 0: x_{k+1} = x_k - 2.5 x_k diverges (a false witness)
    x, held = x0, []
    for _ in range(20):
        x = x + dt * float(np.clip(-25.0 * x, -100, 100))
        held.append(x)
    assert min(1 - abs(v) for v in held) < 0
    zero = np.zeros((1, 20, 1))
    rep = falsify.replay(dyn, ctrl, err, fail, [[x0]], zero, dt=dt, horizon=T)
    assert rep.admissible[0] and not rep.confirmed[0] and rep.min_l[0] >= 0.5 - 1e-9
    for res in (falsify.monte_carlo(dyn, ctrl, err, fail, [[x0], [-0.9]], T, samples=50, dt=dt, progress=False),
                falsify.adversarial(dyn, ctrl, err, fail, [[x0], [-0.9]], T, iterations=20, dt=dt,
                                    progress=False)):
        assert not res.falsified.any() and np.all(res.min_l > 0), res.min_l


# ------------------------------------------------------------------ the replay against solve_ivp
def _planar():
    """p' = v, v' = u + 0.5 sin(3 t) + d; u = clip(-2 p - v + 0.3 tanh(4 p_hat), -1, 1), d in
    [-0.2, 0.3], time-varying; l = 1.2 - p (smooth)."""
    f0 = lambda x, t: jnp.stack([x[1], 0.5 * jnp.sin(3.0 * t)])
    G = lambda x, t: jnp.array([[0.0], [1.0]], x.dtype)
    Gd = lambda x, t: jnp.array([[0.0], [1.0]], x.dtype)
    dyn = rc.ControlAffineDynamics(f0, G, [-1.0], [1.0], Gd=Gd, d_lo=[-0.2], d_hi=[0.3])
    law = lambda xh: (-2.0 * xh[0] - xh[1] + 0.3 * jnp.tanh(4.0 * xh[0])) * jnp.ones(1)
    return dyn, rc.AnalyticController(law), (lambda x: 1.2 - x[0]), law


def test_replay_matches_solve_ivp():
    dyn, ctrl, fail, law = _planar()
    T, dt = 1.0, 0.15  # 7 pieces, the last 0.1 s
    sched = dynmod.piece_schedule(T, dt)
    rng = np.random.default_rng(0)
    B = 4
    x0 = rng.uniform([-0.5, 1.0], [0.5, 1.5], (B, 2))
    e = rng.uniform(-0.1, 0.1, (B, sched.K, 2))
    d = rng.uniform(-0.2, 0.3, (B, sched.K, 1))
    err = rc.BoxError([0.1, 0.1])
    rep = falsify.replay(dyn, ctrl, err, fail, x0, e, dt=dt, horizon=T, disturbances=d, substeps=16)
    assert rep.admissible.all()
    for b in range(B):
        y, ref = x0[b].copy(), [1.2 - x0[b, 0]]
        for k in range(sched.K):
            def f(t, z, k=k):
                u = np.clip(float(law(jnp.asarray(z + e[b, k]))[0]), -1, 1)
                return [z[1], u + 0.5 * np.sin(3 * t) + d[b, k, 0]]

            t0, t1 = sched.starts[k], sched.ends[k]
            sol = solve_ivp(f, (t0, t1), y, rtol=1e-10, atol=1e-12, t_eval=np.linspace(t0, t1, 17)[1:])
            ref += list(1.2 - sol.y[0])
            y = sol.y[:, -1]
        # the replay samples l at the same instants (16 substeps per piece)
        assert abs(rep.min_l[b] - min(ref)) <= max(rep.error_estimate[b], 1e-8), (rep.min_l[b], min(ref))
        assert min(ref) < ref[0] - 0.05  # the minimum lies inside the run, not at its start
        assert rep.error_estimate[b] < 1e-5


# ------------------------------------------------------------------ admissibility of the witnesses
def _scalar(eb_verify=1.5, T=1.0):
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-100.0], [100.0])
    ctrl = rc.AnalyticController(lambda xh: -xh, monotone=True)
    fail = lambda x: 1.0 - jnp.abs(x[0])
    return dyn, ctrl, fail


@pytest.mark.parametrize("bound", [rc.GrowingBoxError([3.0], start=0.1),
                                   lambda t: jnp.atleast_1d(1.5 + 0.6 * jnp.sin(7.0 * t))],
                         ids=["growing", "callable"])
def test_every_saved_witness_piece_is_admissible_at_every_instant(bound):
    dyn, ctrl, fail = _scalar()
    T, dt = 1.0, 0.05
    states = np.linspace(-0.95, 0.95, 13)[:, None]
    sched = dynmod.piece_schedule(T, dt)
    dense = np.stack([np.min([errors.error_bound(bound, t, 1) for t in np.linspace(a, b, 101)], axis=0)
                      for a, b in zip(sched.starts, sched.ends)])  # inf over 101 instants of each piece
    mc = falsify.monte_carlo(dyn, ctrl, bound, fail, states, T, samples=20, dt=dt, progress=False)
    adv = falsify.adversarial(dyn, ctrl, bound, fail, states, T, iterations=15, starts=2, dt=dt, progress=False)
    assert adv.falsified.any() and adv.confirmed[adv.candidates].all()
    for res in (mc, adv):
        assert np.all(np.abs(res.errors) <= dense[None]), (np.abs(res.errors) - dense[None]).max()
    assert np.abs(mc.errors / np.where(dense > 0, dense, 1)[None]).max() > 0.9  # the box is used, not shrunk
    # the bound at the piece's end is not admissible over a piece where the bound varies
    ends = np.stack([errors.error_bound(bound, t, 1) for t in sched.ends])
    rep = falsify.replay(dyn, ctrl, bound, fail, states[:1], ends[None], dt=dt, horizon=T)
    assert not rep.admissible[0] and not rep.confirmed[0]


# ------------------------------------------------------------------ disturbances
def _pushed():
    """x' = clip(-0.5 x_hat, -1, 1) + d, |e| <= 0.1, d in [-1, 1], l = 0.3 - |x|: the error
    alone moves x by at most 0.05 in 1 s; d = 1 throughout reaches 2 (1 - e^{-1/2}) = 0.79."""
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-1.0], [1.0],
                                   Gd=lambda x, t: jnp.eye(1), d_lo=[-1.0], d_hi=[1.0])
    ctrl = rc.AnalyticController(lambda xh: -0.5 * xh, monotone=True)
    return dyn, ctrl, (lambda x: 0.3 - jnp.abs(x[0])), rc.BoxError([0.1])


def test_falsifiers_search_disturbances_and_the_saved_ones_replay():
    dyn, ctrl, fail, err = _pushed()
    T, states = 1.0, np.array([[0.0], [0.05]])
    ver = rc.verify(dyn, ctrl, err, rc.Grid([-2.0], [2.0], [201]), fail, T, progress=False)
    runs = [falsify.monte_carlo(dyn, ctrl, err, fail, states, T, samples=100, dt=0.25, progress=False),
            falsify.adversarial(dyn, ctrl, err, fail, states, T, iterations=20, starts=1, progress=False),
            falsify.value_guided(dyn, ctrl, err, fail, states, ver, keep_errors=True, progress=False)]
    for res in runs:
        assert res.falsified.all(), (res.method, res.min_l)
        K = dynmod.piece_schedule(T, res.dt).K
        assert res.disturbances.shape == (2, K, 1) and np.all(np.abs(res.disturbances) <= 1.0)
        rep = falsify.replay(dyn, ctrl, err, fail, states, res.errors, dt=res.dt, horizon=T,
                             disturbances=res.disturbances)
        assert rep.confirmed.all()
        # d = 0 with the same errors fails nowhere: the disturbance made the witness
        assert not falsify.replay(dyn, ctrl, err, fail, states, res.errors, dt=res.dt, horizon=T).confirmed.any()
    assert np.abs(runs[1].disturbances).mean() > 0.9  # the gradient drives d to its box's ends


# ------------------------------------------------------------------ soundness_report
def test_soundness_report_negative_control():
    """A BRT verified for a smaller bound than the falsifier's must show falsified states
    outside it: x' = -(x + e), l = 1 - |x|, T = 1: the BRT for |e| <= b is |x| >= b - (b - 1) e."""
    dyn, ctrl, fail = _scalar()
    g = rc.Grid([-3.0], [3.0], [241])
    small = rc.verify(dyn, ctrl, rc.BoxError([1.2]), g, fail, 1.0, progress=False)
    large = rc.verify(dyn, ctrl, rc.BoxError([1.5]), g, fail, 1.0, progress=False)
    states = np.linspace(-0.95, 0.95, 39)[:, None]
    adv = falsify.adversarial(dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, iterations=30, progress=False)
    bad = falsify.soundness_report(small, adv)
    # |x| in (0.141, 0.656): falsified for 1.5, safe for 1.2
    expect = int((adv.falsified & (np.abs(states[:, 0]) < 1.2 - 0.2 * math.e - 0.05)).sum())
    assert expect > 0 and bad["falsified_outside_brt"] >= expect
    assert falsify.soundness_report(large, adv)["falsified_outside_brt"] == 0


def test_soundness_report_default_margin_is_one_cell_diagonal_times_grad_v():
    """Nothing moves (G = 0), so V = l = 0.1 - (a p + b q) at every time: grad V is exact."""
    a, b = 0.7, -1.3
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.zeros((2, 1)), [-1.0], [1.0])
    ctrl = rc.AnalyticController(lambda xh: 0.0 * xh[:1], monotone=True)
    g = rc.Grid([-2.0, -1.0], [2.0, 1.0], [41, 51])
    fail = lambda x: 0.1 - (a * x[0] + b * x[1])
    ver = rc.verify(dyn, ctrl, rc.BoxError([0.1, 0.1]), g, fail, 0.5, progress=False)
    margin = math.hypot(*g.spacing) * math.hypot(a, b)
    # states on the line V = 0.5 margin (inside the margin) and V = 2 margin (beyond it)
    s = np.array([[0.2, 0.0], [-0.3, 0.1]])
    v0 = 0.1 - (a * s[:, 0] + b * s[:, 1])
    shift = lambda v: (v0 - v)[:, None] * np.array([a, b]) / (a * a + b * b)
    states = np.concatenate([s + shift(0.5 * margin), s + shift(2.0 * margin)])
    f = falsify.Falsification(states, np.full(4, -1.0), np.empty((0,)), "test", confirmed=np.ones(4, bool))
    rep = falsify.soundness_report(ver, f)
    assert rep["margin"] == pytest.approx(margin, rel=1e-4)
    assert rep["margin_rule"] == "one cell diagonal x |grad V| at the state"
    assert rep["falsified_outside_brt"] == 2 and rep["falsified_outside_brt_without_margin"] == 4


# ------------------------------------------------------------------ counterexamples
def test_counterexample_is_confirmed_by_an_independent_closed_form():
    dyn, ctrl, fail = _scalar()
    err = rc.BoxError([1.5])
    ver = rc.verify(dyn, ctrl, err, rc.Grid([-3.0], [3.0], [241]), fail, 1.0, progress=False)
    r = ver.counterexample(np.array([0.5]))
    assert r is not None and r.confirmed and r.replay_min_l <= -1e-6
    assert np.all(np.abs(r.e) <= 1.5)
    # x' = -(x + e_k) on each piece: x(t_{k+1}) = -e_k + (x_k + e_k) exp(-h)
    x, xs = 0.5, [0.5]
    for e_k, h in zip(r.e[:, 0], np.diff(r.times)):
        x = -e_k + (x + e_k) * math.exp(-h)
        xs.append(x)
    np.testing.assert_allclose(r.x[:, 0], xs, atol=1e-5)
    assert min(1 - abs(v) for v in xs) <= 0
    assert ver.counterexample(np.array([0.05])) is None  # 0.05 < 0.141: safe


def test_counterexample_on_a_reloaded_verification(tmp_path):
    dyn, ctrl, fail = _scalar()
    err = rc.BoxError([1.5])
    ver = rc.verify(dyn, ctrl, err, rc.Grid([-3.0], [3.0], [241]), fail, 1.0, progress=False)
    path = ver.save(str(tmp_path / "v.nc"))
    loaded = rc.load(path)
    with pytest.raises(ValueError, match="pass them"):
        loaded.counterexample(np.array([0.5]))
    r = loaded.counterexample(np.array([0.5]), dynamics=dyn, controller=ctrl, error=err, failure=fail)
    live = ver.counterexample(np.array([0.5]))
    assert r is not None and r.confirmed
    np.testing.assert_allclose(r.x, live.x, atol=1e-6)


# ------------------------------------------------------------------ bad bounds
@pytest.mark.parametrize("bound", [lambda t: jnp.atleast_1d(jnp.nan * t), rc.BoxError(jnp.asarray([jnp.nan]))],
                         ids=["callable", "box"])
def test_monte_carlo_refuses_a_nan_bound(bound):
    dyn, ctrl, fail = _scalar()
    with pytest.raises(ValueError, match="not finite"):
        falsify.monte_carlo(dyn, ctrl, bound, fail, [[0.5]], 1.0, samples=3, progress=False)
