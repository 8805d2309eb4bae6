"""The sampled-data loop (zero-order hold, ``controller_period``) of the falsifiers,
rollouts and the replay, against independent references: scipy's solve of the held loop,
the closed form of a sampled scalar loop, and the continuous loop as the period -> 0."""

from dataclasses import replace

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import rovercore as rc
from rovercore import falsify
from rovercore.dynamics import check_controller_period, loop_pieces
from rovercore.replay import replay
from rovercore.sampled_data import check_period
from rovercore.state_error import StateDependentError

# a pendulum-like loop outside the case studies: x1' = x2, x2' = u - 0.8 sin(x1) + 0.3 cos(t) (a time-varying drift),
# u = clip(-2 x1_hat - 1.2 x2_hat, -1.5, 1.5)
U = 1.5


def pendulum():
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.stack([x[1], -0.8 * jnp.sin(x[0]) + 0.3 * jnp.cos(t)]),
                                   lambda x, t: jnp.array([[0.0], [1.0]]), [-U], [U])
    ctrl = rc.AnalyticController(lambda xh: jnp.stack([-2.0 * xh[0] - 1.2 * xh[1]]))
    return dyn, ctrl


def held_reference(x0, errors, period, horizon, instants_per_piece):
    """scipy (DOP853, rtol 1e-11) of the held loop, piece by piece: the states at the
    pieces' ends and l = 1.2 - |x1| at ``instants_per_piece`` equally spaced instants of each
    piece (its end included), float64."""
    x = np.asarray(x0, float)
    t, ends, ls = 0.0, [], []
    for e in errors:
        h = min(period, horizon - t)
        u = np.clip(-2.0 * (x[0] + e[0]) - 1.2 * (x[1] + e[1]), -U, U)
        f = lambda s, y: [y[1], u - 0.8 * np.sin(y[0]) + 0.3 * np.cos(s)]
        ts = t + h * np.arange(1, instants_per_piece + 1) / instants_per_piece
        sol = solve_ivp(f, (t, t + h), x, method="DOP853", rtol=1e-11, atol=1e-13, t_eval=ts)
        ls.extend(1.2 - np.abs(sol.y[0]))
        x, t = sol.y[:, -1], t + h
        ends.append(x)
    return np.array(ends), np.array(ls)


def test_zoh_replay_rollout_and_trajectories_match_scipy():
    dyn, ctrl = pendulum()
    fail = lambda x: 1.2 - jnp.abs(x[0])
    period, T, dt = 0.15, 1.0, 0.05  # 7 pieces, the last 0.1 s long
    sched, sub = loop_pieces(T, dt, period)
    assert sched.K == 7 and sched.lengths[-1] == pytest.approx(0.1) and sub == 3
    rng = np.random.default_rng(3)
    x0s = np.array([[0.9, 0.4], [-0.7, 1.1], [0.2, -1.3]])
    errs = rng.uniform(-0.2, 0.2, (3, sched.K, 2))
    r = replay(dyn, ctrl, rc.BoxError([0.2, 0.2]), fail, x0s, errs, dt=dt, horizon=T, controller_period=period)
    assert r.admissible.all()
    per_piece = 16 * sub  # the replay's substeps per piece
    for i in range(3):
        ends, ls = held_reference(x0s[i], errs[i], period, T, per_piece)
        # the replay's min over its substep ends against scipy at the same instants
        assert r.min_l[i] == pytest.approx(min(1.2 - abs(x0s[i, 0]), ls.min()), abs=1e-8)
        assert r.error_estimate[i] < 1e-6
        # the falsifiers' float32 loop, at the samples
        xs = falsify.trajectories(dyn, ctrl, x0s[i:i + 1], T, dt, errors=errs[i:i + 1], controller_period=period)[0]
        np.testing.assert_allclose(xs[1:], ends, atol=2e-4)
        # a rollout with the same errors as a user policy: the held control and the states
        ro = rc.rollout.rollout(dyn, ctrl, rc.BoxError([0.2, 0.2]), fail, x0s[i], T,
                                policy=lambda t, x, i=i: errs[i][int(round(t / period))], dt=dt,
                                controller_period=period)
        np.testing.assert_allclose(ro.times, sched.times)
        np.testing.assert_allclose(ro.x[1:], ends, atol=2e-4)
        u_ref = np.clip(-2.0 * (ro.x[:-1, 0] + errs[i][:, 0]) - 1.2 * (ro.x[:-1, 1] + errs[i][:, 1]), -U, U)
        np.testing.assert_allclose(ro.u[:, 0], u_ref, atol=1e-5)
        assert ro.controller_period == period
        # the continuous loop under the same errors is another trajectory (the hold matters here)
        xc = falsify.trajectories(dyn, ctrl, x0s[i:i + 1], T, period, errors=errs[i:i + 1])[0]
        assert np.abs(xc[-1] - xs[-1]).max() > 1e-2


def test_period_to_zero_approaches_the_continuous_loop():
    dyn, ctrl = pendulum()
    x0 = np.array([[1.0, -0.5], [-0.4, 1.2]])
    T = 2.0
    cont = falsify.trajectories(dyn, ctrl, x0, T, 0.002)[:, -1]
    gaps = []
    for period in (0.2, 0.05, 0.0125):
        z = falsify.trajectories(dyn, ctrl, x0, T, 0.0025, controller_period=period)[:, -1]
        gaps.append(np.abs(z - cont).max())
    # first order in the period: a quarter of the period, about a quarter of the gap (gap / period
    # settles to a constant)
    assert gaps[0] > gaps[1] > gaps[2]
    assert gaps[0] / gaps[1] > 2.5 and gaps[1] / gaps[2] > 2.5
    rate = [g / p for g, p in zip(gaps, (0.2, 0.05, 0.0125))]
    assert abs(rate[2] - rate[1]) < 0.1 * rate[2]
    # and the replay's verdicts converge too: min l of the held loop -> the continuous one
    fail = lambda x: 1.2 - jnp.abs(x[0])
    zero = rc.BoxError([0.0, 0.0])
    ref = replay(dyn, ctrl, zero, fail, x0, np.zeros((2, 1000, 2)), dt=0.002, horizon=T).min_l
    d = [np.abs(replay(dyn, ctrl, zero, fail, x0, np.zeros((2, int(T / p), 2)), dt=0.0025, horizon=T,
                       controller_period=p).min_l - ref).max() for p in (0.2, 0.05, 0.0125)]
    assert d[0] > d[2] and d[2] < 5e-3


# the sampled scalar loop with a closed form: x' = u, u = -3 x_hat held over Delta = 0.5 s, |e| <= 0.4,
# failure |x| >= 1, horizon 0.75 s (pieces [0, 0.5), [0.5, 0.75)). Between samples x is linear, so
# its extremes are at the samples: x_1 = -0.5 x_0 - 1.5 e_0, x(0.75) = 0.25 x_1 - 0.75 e_1, and the
# adversary picks the signs, so max |x_1| = 0.5 |x_0| + 0.6 and max |x(0.75)| = 0.125 |x_0| + 0.45 < 1:
# x_0 is unsafe iff |x_0| >= 0.8. The continuous loop x' = -3 (x + e) never leaves |x| <= max(|x_0|, 0.4).
PERIOD, T_S, E_S = 0.5, 0.75, 0.4


def sampled_scalar():
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-100.0], [100.0])
    ctrl = rc.AnalyticController(lambda xh: -3.0 * xh, monotone=True)
    return dyn, ctrl, (lambda x: 1.0 - jnp.abs(x[0]))


STATES = np.linspace(-0.95, 0.95, 39)[:, None]


def test_sampled_falsifiers_against_the_closed_form():
    dyn, ctrl, fail = sampled_scalar()
    err = rc.BoxError([E_S])
    mc = falsify.monte_carlo(dyn, ctrl, err, fail, STATES, T_S, samples=300, progress=False,
                             controller_period=PERIOD)
    adv = falsify.adversarial(dyn, ctrl, err, fail, STATES, T_S, iterations=20, starts=3, progress=False,
                              controller_period=PERIOD)
    for res in (mc, adv):
        assert res.controller_period == PERIOD and "zero-order hold" in res.method
        assert res.errors.shape == (len(STATES), 2, 1)
        # soundness: only states the closed form calls unsafe
        assert np.all(np.abs(STATES[res.falsified, 0]) >= 0.8 - 1e-6), res.method
        # witnesses confirmed again on a finer replay of the held loop
        f = res.falsified
        fine = replay(dyn, ctrl, err, fail, STATES[f], res.errors[f], dt=0.001, horizon=T_S, substeps=32,
                      controller_period=PERIOD)
        assert fine.confirmed.all()
    # 300 samples find the whole outer band (probability of a miss < 1e-2 each at 0.85; fixed seed)
    outer = np.abs(STATES[:, 0]) >= 0.85
    assert mc.falsified[outer].all()
    # the sampled-data verification (the continuous loop under the inflated error) contains them
    ver = rc.verify(dyn, ctrl, err, rc.Grid([-3], [3], [121]), fail, T_S, progress=False, controller_period=PERIOD)
    for res in (mc, adv):
        rep = falsify.soundness_report(ver, res)
        assert rep["falsified_outside_brt"] == 0 and rep["controller_period"] == PERIOD, rep
    # the continuous loop with the same bound falsifies nothing: the hold is what breaks it
    cont = falsify.monte_carlo(dyn, ctrl, err, fail, STATES, T_S, samples=300, progress=False)
    assert cont.falsified.sum() == 0 and cont.controller_period is None


def test_sampled_loop_with_a_state_dependent_bound():
    """The same sampled loop with |e_k| <= 0.2 + 0.2 |x(t_k)|: max |x_1| = 0.5 |x_0| + 1.5 (0.2 + 0.2 |x_0|)
    = 0.8 |x_0| + 0.3 and max |x(0.75)| = 0.4 |x_1| + 0.15, so x_0 is unsafe iff |x_0| >= 0.875 (the
    continuous loop contracts to |x| <= 0.25). The falsifier holds 0.95 of the bound at the sample:
    its own threshold is 0.911, which the outer states +-0.95 pass."""
    dyn, ctrl, fail = sampled_scalar()
    err = StateDependentError(lambda x, t: 0.2 + 0.2 * jnp.abs(x), [-3.0], [3.0])
    mc = falsify.monte_carlo(dyn, ctrl, err, fail, STATES, T_S, samples=300, progress=False,
                             controller_period=PERIOD)
    adv = falsify.adversarial(dyn, ctrl, err, fail, STATES, T_S, iterations=20, starts=2, progress=False,
                              controller_period=PERIOD)
    for res in (mc, adv):
        assert np.all(np.abs(STATES[res.falsified, 0]) >= 0.875), res.method
        # the sample's error is within the bound at the sample's true state
        f = res.falsified
        assert np.all(np.abs(res.errors[f, 0, 0]) <= 0.2 + 0.2 * np.abs(STATES[f, 0]))
    assert mc.falsified[np.abs(STATES[:, 0]) > 0.94].all()
    cont = falsify.monte_carlo(dyn, ctrl, err, fail, STATES, T_S, samples=100, progress=False)
    assert cont.falsified.sum() == 0


def test_value_guided_reads_the_period_from_the_verification():
    dyn, ctrl, fail = sampled_scalar()
    err = rc.BoxError([E_S])
    g = rc.Grid([-3], [3], [121])
    ver = rc.verify(dyn, ctrl, err, g, fail, T_S, progress=False)
    sampled = replace(ver, problem={**ver.problem, "controller_period": PERIOD})
    vg = falsify.value_guided(dyn, ctrl, err, fail, STATES, sampled, progress=False)
    assert vg.controller_period == PERIOD and "zero-order hold" in vg.method
    assert np.all(np.abs(STATES[vg.falsified, 0]) >= 0.8 - 1e-6)
    assert falsify.soundness_report(sampled, vg)["controller_period"] == PERIOD
    # a falsifier of the other loop is not compared with it
    cont = falsify.value_guided(dyn, ctrl, err, fail, STATES[:3], ver, progress=False)
    with pytest.raises(ValueError, match="controller_period"):
        falsify.soundness_report(sampled, cont)
    # the worst-case rollout reads it as well, and its confirmation replays the held loop
    r = rc.rollout.rollout(dyn, ctrl, err, fail, STATES[0], T_S, policy="worst", verification=sampled)
    assert r.controller_period == PERIOD and len(r.times) == 3
    assert rc.rollout.confirm(r, dyn, ctrl, err, fail, dt=0.01).confirmed is not None


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf"), "fast", "0.05", True, [0.05]])
def test_bad_controller_periods_are_refused(bad):
    dyn, ctrl, fail = sampled_scalar()
    err = rc.BoxError([E_S])
    with pytest.raises(ValueError, match="controller_period"):
        check_controller_period(bad)
    for call in (lambda: falsify.monte_carlo(dyn, ctrl, err, fail, STATES[:2], T_S, samples=2, progress=False,
                                             controller_period=bad),
                 lambda: falsify.adversarial(dyn, ctrl, err, fail, STATES[:2], T_S, iterations=1, starts=1,
                                             progress=False, controller_period=bad),
                 lambda: replay(dyn, ctrl, err, fail, STATES[:1], np.zeros((1, 2, 1)), dt=0.01, horizon=T_S,
                                controller_period=bad),
                 lambda: rc.rollout.rollout(dyn, ctrl, err, fail, [0.1], T_S, policy="zero",
                                            controller_period=bad),
                 lambda: falsify.trajectories(dyn, ctrl, STATES[:1], T_S, 0.01, controller_period=bad)):
        with pytest.raises(ValueError, match="controller_period"):
            call()
    assert check_controller_period(None) is None and check_controller_period(0.05) == 0.05
    # numbers of any real type are periods; the sampled-data bound takes the same check
    assert check_controller_period(np.float32(0.25)) == 0.25 and check_controller_period(np.asarray(1)) == 1.0
    assert check_period(np.float64(0.05), T_S) == 0.05
