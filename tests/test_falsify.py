"""Falsifiers never break a state reported safe; deep BRT states are really falsified."""

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore import falsify
from rovercore.cases import taxinet


def scalar_problem(eb=1.5):
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-100.0], [100.0])
    ctrl = rc.AnalyticController(lambda xh: -xh, monotone=True)
    fail = lambda x: 1.0 - jnp.abs(x[0])
    g = rc.Grid([-3], [3], [241])
    ver = rc.verify(dyn, ctrl, rc.BoxError([eb]), g, fail, 1.0, progress=False)
    return dyn, ctrl, fail, ver


def test_scalar_loop_falsifiers_are_sound_and_find_deep_states():
    dyn, ctrl, fail, ver = scalar_problem()
    states = np.linspace(-0.95, 0.95, 39)[:, None]
    mc = falsify.monte_carlo(dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, samples=30, progress=False)
    adv = falsify.adversarial(dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, iterations=40, progress=False)
    for res in (mc, adv):
        rep = falsify.soundness_report(ver, res)
        assert rep["falsified_outside_brt"] == 0, rep
    # the adversary pushes away from 0 at full error: every state with |x| > 0.1408 + margin fails
    deep = np.abs(states[:, 0]) > 0.2
    assert adv.falsified[deep].all()
    # random errors mostly cancel: sampling misses what the adversary finds
    assert adv.falsified.sum() > mc.falsified.sum()
    assert set(mc.snapshots) == {10, 30}
    # the reported error signal reproduces the reported minimum and respects the bound
    b = int(np.argmax(adv.falsified))
    m, _ = falsify.simulate(dyn, ctrl, fail, jnp.asarray(states[b], jnp.float32), jnp.asarray(adv.errors[b]), 0.01)
    assert float(m) == pytest.approx(adv.min_l[b], abs=1e-5)
    assert np.all(np.abs(adv.errors) <= 1.5 + 1e-6)


def test_taxiing_falsifier_never_breaks_a_safe_state():
    cfg = taxinet.TaxiNetConfig(grid=(61, 61), bound=(4.0, 0.15), horizon=10.0, progress=False)
    dyn, ctrl, grid, failure, x0 = taxinet.problem(cfg)
    err = taxinet.error_box(cfg, 2)
    fail = lambda x: cfg.half_width - jnp.abs(x[0])
    ver = rc.verify(dyn, ctrl, err, grid, fail, cfg.horizon, progress=False)
    rng = np.random.default_rng(0)
    states = np.stack([rng.uniform(-9.5, 9.5, 48), rng.uniform(-0.45, 0.45, 48)], -1)
    adv = falsify.adversarial(dyn, ctrl, err, fail, states, cfg.horizon, dt=0.05, iterations=30, starts=2,
                              progress=False)
    rep = falsify.soundness_report(ver, adv)
    assert rep["falsified_outside_brt"] == 0, rep
    assert rep["falsified"] > 0  # the BRT is not empty here, and the search finds some of it


@pytest.mark.parametrize("method", ["monte_carlo", "adversarial"])
def test_batches_of_states_equal_one_call(method):
    """Random signals are keyed by the global state index: units of 7 states reproduce one
    call on all 39 (what makes Dask batches identical to a serial run)."""
    dyn, ctrl, fail, _ = scalar_problem()
    states = np.linspace(-0.995, 0.995, 39)[:, None]  # sampling falsifies the outermost
    opts = {"samples": 120, "batch": 64} if method == "monte_carlo" else {"iterations": 15, "batch": 16}
    fn = getattr(falsify, method)
    whole = fn(dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, progress=False, **opts)
    parts = falsify.in_batches(method, dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, states_per_unit=7,
                               scheduler="inprocess", progress=False, **opts)
    np.testing.assert_array_equal(parts.min_l, whole.min_l)
    np.testing.assert_array_equal(parts.errors, whole.errors)
    # the replay's verdicts travel with the units
    assert whole.falsified.any()
    np.testing.assert_array_equal(parts.confirmed, whole.confirmed)
    np.testing.assert_array_equal(parts.replay_min_l, whole.replay_min_l)
    if method == "monte_carlo":
        assert set(parts.snapshots) == {10, 100, 120}
        for k in whole.snapshots:
            np.testing.assert_array_equal(parts.snapshots[k], whole.snapshots[k])
        # the running minimum is monotone in the number of samples
        assert np.all(parts.snapshots[100] <= parts.snapshots[10])


@pytest.mark.parametrize("method", ["monte_carlo", "adversarial"])
def test_stopping_at_falsification_changes_no_verdict(method):
    """A falsified state gets no more samples / starts: every snapshot's verdicts and the
    minima of the states never falsified are those of the full search."""
    dyn, ctrl, fail, _ = scalar_problem()
    states = np.linspace(-0.995, 0.995, 41)[:, None]  # sampling falsifies only the outermost
    opts = {"samples": 120, "batch": 64} if method == "monte_carlo" else {"iterations": 15, "batch": 16,
                                                                             "starts": 3}
    fn = getattr(falsify, method)
    full = fn(dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, progress=False, stop_when_falsified=False, **opts)
    cut = fn(dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, progress=False, **opts)
    assert 0 < full.falsified.sum() < len(states)  # both kinds of state occur
    np.testing.assert_array_equal(cut.falsified, full.falsified)
    np.testing.assert_array_equal(cut.min_l[~full.falsified], full.min_l[~full.falsified])
    assert np.all(cut.min_l[full.falsified] >= full.min_l[full.falsified])  # the search stopped early
    for k in full.snapshots:
        np.testing.assert_array_equal(cut.snapshots[k] <= 0, full.snapshots[k] <= 0)


def test_adversarial_seeded_by_the_value_guided_signal_keeps_what_the_seed_found():
    dyn, ctrl, fail, ver = scalar_problem()
    states = np.linspace(-0.95, 0.95, 39)[:, None]
    err = rc.BoxError([1.5])
    vg = falsify.value_guided(dyn, ctrl, err, fail, states, ver, keep_errors=True, progress=False)
    assert vg.errors.shape == (39, 100, 1) and np.all(np.abs(vg.errors) <= 1.5 + 1e-6)
    assert vg.falsified.sum() > 0
    # the stored signal replays to the reported minimum
    b = int(np.argmax(vg.falsified))
    m, _ = falsify.simulate(dyn, ctrl, fail, jnp.asarray(states[b], jnp.float32), jnp.asarray(vg.errors[b]), 0.01)
    assert float(m) == pytest.approx(vg.min_l[b], abs=1e-4)
    adv = falsify.adversarial(dyn, ctrl, err, fail, states, 1.0, iterations=3, starts=1, init_errors=vg.errors,
                              progress=False)
    assert np.all(adv.min_l <= vg.min_l + 1e-4) and np.all(adv.falsified[vg.falsified])
    # a seed that falsifies is kept unsearched: its own signal and minimum; searching every seed
    # (no stop) falsifies the same states
    np.testing.assert_array_equal(adv.errors[vg.falsified], np.clip(vg.errors[vg.falsified], -1.5, 1.5))
    searched = falsify.adversarial(dyn, ctrl, err, fail, states, 1.0, iterations=3, starts=1,
                                   init_errors=vg.errors, stop_when_falsified=False, progress=False)
    np.testing.assert_array_equal(adv.falsified, searched.falsified)
    assert np.all(searched.min_l[vg.falsified] <= adv.min_l[vg.falsified] + 1e-6)
    parts = falsify.in_batches("adversarial", dyn, ctrl, err, fail, states, 1.0, states_per_unit=7,
                               scheduler="inprocess", progress=False, iterations=3, starts=1,
                               init_errors=vg.errors)
    np.testing.assert_array_equal(parts.min_l, adv.min_l)
    with pytest.raises(ValueError, match="init_errors must be"):
        falsify.adversarial(dyn, ctrl, err, fail, states, 1.0, iterations=3, init_errors=vg.errors[:, :50],
                            progress=False)


def test_dubins_exact_step_matches_fine_rk4():
    import jax

    from rovercore.systems import dubins_car

    dyn = dubins_car()
    rng = np.random.default_rng(0)
    for dt in (0.01, 0.3, 2.0):  # small arcs (the series) and large ones (sin z / z)
        x = jnp.asarray(rng.uniform([-5, -5, -np.pi], [5, 5, np.pi], (64, 3)), jnp.float32)
        u = jnp.asarray(rng.uniform(-1, 1, (64, 1)), jnp.float32).at[0].set(0.0)
        exact = jax.vmap(lambda a, b: dyn.exact_step(a, b, dt, *dyn._args()))(x, u)
        y = np.asarray(x, np.float64)
        h = dt / 2000
        for _ in range(2000):  # RK4 in float64 with tiny steps as the reference
            f = lambda z: np.stack([np.cos(z[:, 2]), np.sin(z[:, 2]), np.asarray(u[:, 0], np.float64)], -1)
            k1 = f(y); k2 = f(y + h / 2 * k1); k3 = f(y + h / 2 * k2); k4 = f(y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(np.asarray(exact), y, atol=2e-5 * max(1.0, dt))


def test_rollouts_follow_the_same_loop_as_the_falsifiers():
    """A rollout's signal replayed through falsify.trajectories gives its trajectory: the
    compiled scan (value-guided, "random"/"zero"/"worst") and the Python loop (user policies)
    step the same loop (dynamics.loop_step: the control re-evaluated at every RK4 stage)."""
    from rovercore.rollout import rollout
    from rovercore.systems import dubins_car

    dyn = dubins_car(1.0, 1.0)
    law = rc.AnalyticController(lambda xh: jnp.clip(-2.0 * jnp.sin(xh[2:3]) - 0.5 * xh[1:2], -1.0, 1.0))
    fail = lambda x: 10.0 - jnp.abs(x[0])
    x0 = np.array([0.5, 1.5, 0.8])
    err = rc.BoxError([0.2, 0.2, 0.1])
    for policy in ("random", lambda t, x: np.array([0.1, -0.2, 0.05]) * np.cos(t)):
        r = rollout(dyn, law, err, fail, x0, 5.0, policy=policy, dt=0.5)
        xs = falsify.trajectories(dyn, law, x0[None], 5.0, 0.5, errors=r.e[None])[0]
        assert np.abs(np.diff(r.u[:, 0])).max() > 0.1  # the turn rate varies along the run
        np.testing.assert_allclose(r.x, xs, atol=2e-6)


def test_monte_carlo_signal_reproduces_its_minimum_and_keeps_collisions_before_nan():
    from rovercore.systems import dubins_car

    dyn = dubins_car()
    obs = (3.0, 0.0, 0.5)
    failure = lambda x: jnp.sqrt((x[0] - obs[0]) ** 2 + (x[1] - obs[1]) ** 2) - obs[2]

    class Straight:  # drives straight; NaN (outside its domain) once p_x > 4
        monotone = True

        def one(self, xhat):
            return jnp.where(xhat[0] > 4.0, jnp.nan, 0.0) * jnp.ones(1)

    states = np.array([[1.0, 0.0, 0.0], [1.0, 2.0, 0.0], [1.0, 0.45, 0.0]], np.float32)
    r = falsify.monte_carlo(dyn, Straight(), rc.BoxError([0.2, 0.2, 0.05]), failure, states, 5.0, samples=20,
                            progress=False)
    # state 0 drives through the obstacle, then leaves the controller's domain: still falsified
    assert r.falsified[0] and not r.falsified[1]
    for i in range(3):
        m, _ = falsify.simulate(dyn, Straight(), failure, jnp.asarray(states[i]), jnp.asarray(r.errors[i]), r.dt)
        assert float(m) == pytest.approx(float(r.min_l[i]), abs=1e-6)
    e = r.errors.reshape(-1, 3) / np.array([0.2, 0.2, 0.05])
    assert np.all(np.abs(e) <= 1 + 1e-6) and np.abs(e).mean() == pytest.approx(0.5, abs=0.05)  # uniform in the box


def test_trajectories_follow_the_dubins_arc_and_check_shapes():
    from rovercore.systems import dubins_car

    dyn = dubins_car(1.0, 1.0)
    turn = rc.AnalyticController(lambda xh: jnp.array([0.5]) + 0 * xh[:1])
    x0 = np.array([[1.0, 2.0, 0.3], [0.0, 0.0, -1.0]])
    xs = falsify.trajectories(dyn, turn, x0, 2.0, 0.1)
    assert xs.shape == (2, 21, 3) and np.allclose(xs[:, 0], x0)
    t = np.arange(21) * 0.1
    th = x0[:, 2:3] + 0.5 * t  # constant turn rate w: a circle of radius v / w = 2
    assert np.allclose(xs[..., 2], th, atol=1e-5)
    assert np.allclose(xs[..., 0], x0[:, :1] + 2 * (np.sin(th) - np.sin(x0[:, 2:3])), atol=1e-4)
    assert np.allclose(xs[..., 1], x0[:, 1:2] - 2 * (np.cos(th) - np.cos(x0[:, 2:3])), atol=1e-4)
    with pytest.raises(ValueError, match="errors must be"):
        falsify.trajectories(dyn, turn, x0, 2.0, 0.1, errors=np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="duration"):
        falsify.trajectories(dyn, turn, x0, 0.0, 0.1)


def test_soundness_report_reads_nan_margins_as_none_and_counts_off_grid_states():
    dyn, ctrl, fail, ver = scalar_problem()
    states = np.array([[-2.9], [-0.5], [0.0], [0.7], [2.0], [5.0]])  # the last is off the grid [-3, 3]
    f = falsify.Falsification(states, np.full(len(states), -1.0), np.empty((0,)), "test", {}, 0.01,
                              confirmed=np.ones(len(states), bool))
    assert not falsify.Falsification(states, f.min_l, f.errors, "unreplayed").falsified.any()
    nan = falsify.soundness_report(ver, f, margin=np.full(len(states), np.nan))
    zero = falsify.soundness_report(ver, f, margin=0.0)
    # with no margin, "outside beyond the margin" is "outside", less the off-grid state (V is NaN there)
    assert nan["falsified_outside_brt"] == zero["falsified_outside_brt"] == \
        zero["falsified_outside_brt_without_margin"] - zero["falsified_off_grid"]
    assert nan["falsified_off_grid"] == 1 and np.isfinite(nan["margin"])


def test_trajectories_reuse_one_program_for_new_network_weights():
    # DAgger rolls out a new MLP every round: its weights are arguments, not constants
    from rovercore import programs
    from rovercore.controllers import MLPController
    from rovercore.systems import dubins_car

    dyn = dubins_car(1.0, 1.0)
    rng = np.random.default_rng(3)

    def net(seed):
        r = np.random.default_rng(seed)
        ws = [(r.standard_normal((16, 4)), r.standard_normal(16)), (r.standard_normal((1, 16)) / 4, np.zeros(1))]
        return MLPController(ws, ("relu", "identity"), 3, (2,), u_lo=[-1.0], u_hi=[1.0])

    class Opaque:  # not a pytree: the program closes over it
        def __init__(self, inner):
            self.inner = inner

        def one(self, xhat):
            return self.inner.one(xhat)

    x0 = rng.uniform([0, -2, -3], [5, 2, 3], (7, 3))
    a, b = net(0), net(1)
    xa = falsify.trajectories(dyn, a, x0, 1.0, 0.05)
    xb = falsify.trajectories(dyn, b, x0, 1.0, 0.05)
    run = [p for k, (p, objs) in programs._PROGRAMS.items() if k[0] == "trajectories" and objs[0] is dyn]
    assert len(run) == 1 and run[0]._cache_size() == 1  # one program, compiled once for both networks
    assert not np.allclose(xa, xb)  # and really used its own weights
    np.testing.assert_allclose(xb, falsify.trajectories(dyn, Opaque(b), x0, 1.0, 0.05), atol=1e-5)


def test_a_registered_kernel_only_chooses_the_samples(monkeypatch):
    """A Monte Carlo kernel backend is found through the registry: "auto" takes it for the
    problems it supports, an unknown name lists the registered ones, and what it returns only
    picks the samples: min_l is the chosen sample's rollout through ``simulate`` and a state is
    falsified only when the independent replay confirms it (a kernel that claims every
    rollout of sample 3 collides falsifies no truly safe state)."""
    from rovercore.falsify import backends

    monkeypatch.setattr(backends, "_KERNELS", {})
    dyn, ctrl, fail, _ = scalar_problem()
    err = rc.BoxError([1.5])

    class Claims:
        name, lanes, description = "claims", 4, "claiming kernel"

        def available(self):
            return True

        def unsupported_reason(self, dynamics, controller, failure, dt):
            return None if failure is fail else "only the scalar problem's failure function"

        def minima(self, dynamics, controller, failure, states, sids, js, seed, ebar, lengths, speed_bound):
            return np.where(np.asarray(js) == 3, -1.0, 1.0)

    falsify.register_kernel(Claims())
    other = lambda x: fail(x)
    assert falsify.choose_kernel("auto", dyn, ctrl, fail, 0.01).name == "claims"
    assert falsify.choose_kernel("auto", dyn, ctrl, other, 0.01) is None
    assert falsify.choose_kernel("jax", dyn, ctrl, fail, 0.01) is None
    with pytest.raises(ValueError, match="backend must be .*'claims'"):
        falsify.monte_carlo(dyn, ctrl, err, fail, [[0.0]], 1.0, samples=8, backend="gpu", progress=False)
    with pytest.raises(ValueError, match="only the scalar problem"):
        falsify.monte_carlo(dyn, ctrl, err, other, [[0.0]], 1.0, samples=8, backend="claims", progress=False)
    # x' = -(x + e), |e| <= 1.5: from 0, |x(1)| <= 1.5 (1 - 1/e) < 1, safe whatever the signal
    states = np.array([[0.0], [0.95]])
    r = falsify.monte_carlo(dyn, ctrl, err, fail, states, 1.0, samples=8, progress=False)
    assert "claiming kernel" in r.method
    for i in range(len(states)):
        m, _ = falsify.simulate(dyn, ctrl, fail, jnp.asarray(states[i], jnp.float32), jnp.asarray(r.errors[i]), 0.01)
        assert r.min_l[i] == pytest.approx(float(m), abs=1e-6)
    assert r.min_l[0] > 0 and not r.falsified[0]
    np.testing.assert_array_equal(r.falsified, (r.min_l <= 0) & r.confirmed)
    jax_run = falsify.monte_carlo(dyn, ctrl, err, fail, states, 1.0, samples=8, backend="jax", progress=False)
    assert "(jax)" in jax_run.method
    assert np.all(jax_run.min_l <= r.min_l + 1e-6)  # the jax path takes the true minimum over the same samples
