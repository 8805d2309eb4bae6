"""Falsifiers, rollouts and the replay under a state-dependent error bound ebar(x, t).

The reference is the scalar loop x' = u, u = -k x_hat, x_hat = x + e, |e| <= a + b |x|,
failure |x| >= c, whose worst case has a closed form: pushing outward at full size gives
x' = k ((b - 1) x + a) for x > 0, so from |x0| the largest |x(t)| is
(|x0| + a / beta) exp(k beta t) - a / beta (beta = b - 1), and by comparison no admissible
signal does better: x0 is unsafe within T iff that reaches c by T.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore import falsify
from rovercore.dynamics import STATE_BOUND_SHRINK
from rovercore.falsify.backends import choose_kernel, register_kernel
from rovercore.replay import replay
from rovercore.state_error import GridError, RegionError, StateDependentError

K_GAIN, A, B, C, T = 1.0, 0.1, 1.5, 1.0, 1.0
DT = 0.05


def scalar(k=K_GAIN):
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-100.0], [100.0])
    ctrl = rc.AnalyticController(lambda xh: -k * xh, monotone=True)
    return dyn, ctrl


def bound(a=A, b=B):
    return StateDependentError(lambda x, t: a + b * jnp.abs(x), [-3.0], [3.0])


def fail(x):
    return C - jnp.abs(x[0])


def worst_reach(x0, t, a=A, b=B, k=K_GAIN):
    """The closed form: the largest |x(t)| any admissible signal reaches from x0 (b > 1)."""
    beta = b - 1.0
    return (np.abs(x0) + a / beta) * np.exp(k * beta * t) - a / beta


def threshold(a=A, b=B, k=K_GAIN):
    """The smallest |x0| that is unsafe within T (worst_reach(x0, T) = C)."""
    beta = b - 1.0
    return (C + a / beta) * np.exp(-k * beta * T) - a / beta


STATES = np.linspace(-0.95, 0.95, 20)[:, None]


@pytest.fixture(scope="module")
def runs():
    dyn, ctrl = scalar()
    err = bound()
    adv = falsify.adversarial(dyn, ctrl, err, fail, STATES, T, dt=DT, iterations=25, starts=2, progress=False)
    mc = falsify.monte_carlo(dyn, ctrl, err, fail, STATES, T, dt=DT, samples=100, progress=False)
    return dyn, ctrl, err, adv, mc


def test_falsified_states_are_truly_unsafe_and_deep_ones_found(runs):
    dyn, ctrl, err, adv, mc = runs
    thr = threshold()
    for res in (adv, mc):
        f = res.falsified
        # soundness: the closed form says every falsified state can be driven into |x| >= c
        assert np.all(worst_reach(STATES[f, 0], T) >= C), (res.method, STATES[f, 0])
        assert np.all(np.abs(STATES[f, 0]) >= thr)
        assert "ebar(x(t), t)" in res.method
    # the adversary, held at STATE_BOUND_SHRINK of the bound, reaches every state whose
    # closed form with the shrunk bound fails (a margin of 0.05 in x0 for the float32 loop)
    thr_shrunk = threshold(A * STATE_BOUND_SHRINK, B * STATE_BOUND_SHRINK)
    assert thr_shrunk < 0.7
    deep = np.abs(STATES[:, 0]) >= thr_shrunk + 0.05
    assert deep.sum() >= 4 and adv.falsified[deep].all()
    # the errors held lie inside the bound at the piece starts of the falsifier's own loop
    assert np.all(np.abs(adv.errors) <= A + B * 3.0)


def test_falsified_states_lie_in_the_verified_brt(runs):
    """verify() with the state-dependent bound (per-node control sets) against the falsifiers:
    no confirmed witness outside its BRT, and the BRT's inner edge near the closed form's."""
    dyn, ctrl, err, adv, mc = runs
    ver = rc.verify(dyn, ctrl, err, rc.Grid([-3], [3], [121]), fail, T, progress=False)
    for res in (adv, mc):
        rep = falsify.soundness_report(ver, res)
        assert rep["falsified_outside_brt"] == 0 and rep["controller_period"] is None, rep
    assert falsify.soundness_report(ver, adv)["falsified"] >= 6
    v = np.asarray(ver.at(STATES, 0.0))
    assert np.all(v[np.abs(STATES[:, 0]) >= threshold() + 0.05] <= 0)


def test_global_inf_falsifies_nothing_where_the_state_bound_does(runs):
    """The sound but weak old behaviour: with only the global inf (ebar = a) the loop
    contracts to |x| <= a, so nothing in (-c, c) is falsified."""
    dyn, ctrl, err, adv, _ = runs
    old = falsify.adversarial(dyn, ctrl, rc.BoxError([A]), fail, STATES, T, dt=DT, iterations=25, starts=2,
                              progress=False)
    assert old.falsified.sum() == 0
    assert adv.falsified.sum() >= 4


def test_witnesses_are_admissible_on_a_finer_replay(runs):
    dyn, ctrl, err, adv, mc = runs
    f = adv.falsified
    fine = replay(dyn, ctrl, err, fail, STATES[f], adv.errors[f], dt=DT, horizon=T, substeps=128)
    assert fine.admissible.all() and fine.confirmed.all()
    # independently of the replay: float64 Euler-free exact flow of each held piece (x' = -k (x + e)
    # is linear), checking |e_k| <= ebar(x(s)) at 200 instants of every piece
    for x0, es in zip(STATES[f, 0], adv.errors[f, :, 0]):
        x = x0
        for e in es:
            s = np.linspace(0.0, DT, 200)
            xs = -e + (x + e) * np.exp(-K_GAIN * s)
            assert np.all(np.abs(e) <= A + B * np.abs(xs) + 1e-12)
            x = xs[-1]


def test_witness_leaving_the_bound_inside_its_piece_is_not_confirmed():
    """One piece from x0 = 0.5 with e = ebar(x0) = 0.85: admissible at the piece's start,
    but the state falls toward 0 and ebar(x(s)) with it, so the held error leaves the bound
    at once. The loop reaches l <= -0.04, yet the replay must refuse it; in the sampled
    loop (the error belongs to the sample only) the same witness is admissible."""
    dyn, ctrl = scalar()
    err = bound()
    l = lambda x: x[0] - 0.3  # fails at x <= 0.3
    x0, h = 0.5, 0.2
    e = A + B * x0
    s = np.linspace(0, h, 50)[1:]
    xs = -e + (x0 + e) * np.exp(-s)  # the exact flow under the held error
    assert np.all(e > A + B * np.abs(xs)) and xs[-1] - 0.3 < -0.04
    r = replay(dyn, ctrl, err, l, [[x0]], [[[e]]], dt=h, horizon=h)
    assert not r.admissible[0] and not r.confirmed[0]
    assert r.min_l[0] < -0.04  # it is the admissibility, not the margin, that refuses it
    # a slightly smaller error that still leaves the bound is refused too
    r2 = replay(dyn, ctrl, err, l, [[x0]], [[[0.9 * e]]], dt=h, horizon=h)
    assert not r2.admissible[0]
    # zero-order hold: x_hat sampled at t_0 only, |e_0| <= ebar(x(t_0)) holds
    z = replay(dyn, ctrl, err, l, [[x0]], [[[e]]], dt=0.01, horizon=h, controller_period=h)
    assert z.admissible[0] and z.confirmed[0]
    # and beyond the bound at the sample: refused in the sampled loop as well
    z2 = replay(dyn, ctrl, err, l, [[x0]], [[[1.01 * e]]], dt=0.01, horizon=h, controller_period=h)
    assert not z2.admissible[0]


def test_value_guided_and_rollout_draw_inside_the_state_bound(runs):
    dyn, ctrl, err, adv, _ = runs
    g = rc.Grid([-3], [3], [121])
    ver = rc.verify(dyn, ctrl, rc.BoxError([A + B]), g, fail, T, progress=False)  # a V for the policy's gradient
    vg = falsify.value_guided(dyn, ctrl, err, fail, STATES, ver, dt=DT, keep_errors=True, progress=False)
    f = vg.falsified
    assert np.all(worst_reach(STATES[f, 0], T) >= C)
    deep = np.abs(STATES[:, 0]) >= threshold(A * STATE_BOUND_SHRINK, B * STATE_BOUND_SHRINK) + 0.05
    assert vg.falsified[deep].all()
    # the worst-case rollout from one state reproduces the value-guided signal and is confirmed
    i = int(np.flatnonzero(deep)[-1])
    r = rc.rollout.rollout(dyn, ctrl, err, fail, STATES[i], T, policy="worst", verification=ver, dt=DT)
    np.testing.assert_allclose(r.e, vg.errors[i], atol=1e-6)
    assert rc.rollout.confirm(r, dyn, ctrl, err, fail, dt=DT).confirmed
    # the errors the worst case holds grow with |x| (the bound's own size), beyond the global inf a
    assert np.abs(r.e[-1, 0]) > 3 * A
    # a user policy outside ebar(x_k) at a piece start is refused with the bound in the message
    with pytest.raises(ValueError, match="outside the bound"):
        rc.rollout.rollout(dyn, ctrl, err, fail, [0.5], 0.2, policy=lambda t, x: np.array([A + B * 0.6]), dt=DT)


def test_monte_carlo_batches_equal_one_call(runs):
    dyn, ctrl, err, _, mc = runs
    parts = falsify.in_batches("monte_carlo", dyn, ctrl, err, fail, STATES, T, states_per_unit=7,
                               scheduler="inprocess", progress=False, samples=100, dt=DT)
    np.testing.assert_array_equal(parts.min_l, mc.min_l)
    np.testing.assert_array_equal(parts.errors, mc.errors)
    np.testing.assert_array_equal(parts.confirmed, mc.confirmed)
    # the signals reproduce the falsifier's minimum through simulate (float32 rounding)
    i = int(np.argmin(mc.min_l))
    m, _ = falsify.simulate(dyn, ctrl, fail, jnp.asarray(STATES[i], jnp.float32), jnp.asarray(mc.errors[i]), DT,
                            horizon=T)
    assert float(m) == pytest.approx(float(mc.min_l[i]), abs=1e-5)


class _FakeKernel:
    name, lanes, description = "fake-b", 1, "a kernel that is never run"

    def available(self):
        return False

    def unsupported_reason(self, dynamics, controller, failure, dt):
        return None

    def minima(self, *args):
        raise AssertionError("not to be run")


def test_kernels_refuse_state_bounds_and_the_hold():
    dyn, ctrl = scalar()
    register_kernel(_FakeKernel())
    assert choose_kernel("fake-b", dyn, ctrl, fail, 0.01) is not None
    assert choose_kernel("auto", dyn, ctrl, fail, 0.01, error=bound()) is None
    with pytest.raises(ValueError, match="state-dependent"):
        choose_kernel("fake-b", dyn, ctrl, fail, 0.01, error=bound())
    with pytest.raises(ValueError, match="zero-order hold"):
        choose_kernel("fake-b", dyn, ctrl, fail, 0.01, controller_period=0.1)


def test_grid_and_region_bounds():
    """A GridError with nodes at the kink of a + b|x| interpolates it exactly (the closed form
    holds); a RegionError jumps between regions (0.3 for |x| < 0.5, 1.2 beyond), the sharp
    case for a held error: every confirmed witness must stay in its region's box all along."""
    dyn, ctrl = scalar()
    g = rc.Grid([-3], [3], [61])
    grid_err = GridError(g, (A + B * np.abs(g.axes[0]))[:, None])
    states = STATES[::2]
    adv = falsify.adversarial(dyn, ctrl, grid_err, fail, states, T, dt=DT, iterations=25, starts=2, progress=False)
    assert np.all(worst_reach(states[adv.falsified, 0], T) >= C)
    deep = np.abs(states[:, 0]) >= threshold(A * STATE_BOUND_SHRINK, B * STATE_BOUND_SHRINK) + 0.05
    assert deep.any() and adv.falsified[deep].all()

    region = RegionError([0], [[-0.5, 0.5]], [[1.2], [0.3], [1.2]])
    mc = falsify.monte_carlo(dyn, ctrl, region, fail, states, T, dt=DT, samples=100, progress=False)
    adv2 = falsify.adversarial(dyn, ctrl, region, fail, states, T, dt=DT, iterations=25, starts=2, progress=False)
    assert adv2.falsified.sum() >= 2  # beyond |x| = 0.5 the bound is 1.2: pushing out reaches |x| = 1
    for res in (mc, adv2):
        f = res.falsified
        fine = replay(dyn, ctrl, region, fail, states[f], res.errors[f], dt=DT, horizon=T, substeps=128)
        assert fine.admissible.all() and fine.confirmed.all()
        for x0, es in zip(states[f, 0], res.errors[f, :, 0]):
            x = x0
            for e in es:  # the exact flow of x' = -(x + e) on each piece, 200 instants
                xs = -e + (x + e) * np.exp(-K_GAIN * np.linspace(0.0, DT, 200))
                assert np.all(np.abs(e) <= np.where(np.abs(xs) < 0.5, 0.3, 1.2))
                x = xs[-1]


def test_table_controller_worst_case_under_the_state_bound():
    """A non-monotone table (its exact worst case over boxes, ``worst_error_program``): the
    value-guided falsifier and the worst-case rollout agree under a state-dependent bound, and
    their confirmed witnesses are admissible on a finer replay."""
    dyn, _ = scalar()
    g = rc.Grid([-6], [6], [121])  # the table's grid; the verification's is inside it by the error's margin
    rng = np.random.default_rng(1)
    table = (-g.axes[0] + 0.4 * rng.standard_normal(121)).astype(np.float32)[:, None]
    ctrl = rc.TabulatedController(g, table)
    err = StateDependentError(lambda x, t: A + B * jnp.abs(x), [-2.0], [2.0])
    ver = rc.verify(dyn, ctrl, rc.BoxError([A + 2 * B]), rc.Grid([-2], [2], [41]), fail, T, progress=False)
    states = np.linspace(-0.9, 0.9, 7)[:, None]
    vg = falsify.value_guided(dyn, ctrl, err, fail, states, ver, dt=DT, keep_errors=True, progress=False)
    assert ctrl.worst_case_label in vg.method
    for i in (0, 3, 6):
        r = rc.rollout.rollout(dyn, ctrl, err, fail, states[i], T, policy="worst", verification=ver, dt=DT)
        assert ctrl.worst_case_label in r.policy
        np.testing.assert_allclose(r.e, vg.errors[i], atol=1e-6)
    f = vg.falsified
    assert f.sum() >= 2
    fine = replay(dyn, ctrl, err, fail, states[f], vg.errors[f], dt=DT, horizon=T, substeps=128)
    assert fine.admissible.all() and fine.confirmed.all()
    # the errors held never exceed the bound at the piece start's state
    xs = np.stack([rc.rollout.rollout(dyn, ctrl, err, fail, s, T, policy="worst", verification=ver, dt=DT).x[:-1]
                   for s in states[:2]])
    assert np.all(np.abs(vg.errors[:2]) <= A + B * np.abs(xs) + 1e-6)
