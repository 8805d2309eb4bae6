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
    states = np.linspace(-0.95, 0.95, 39)[:, None]
    opts = {"samples": 120, "batch": 64} if method == "monte_carlo" else {"iterations": 15, "batch": 16}
    fn = getattr(falsify, method)
    whole = fn(dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, progress=False, **opts)
    parts = falsify.in_batches(method, dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, states_per_unit=7,
                               scheduler="inprocess", progress=False, **opts)
    np.testing.assert_array_equal(parts.min_l, whole.min_l)
    np.testing.assert_array_equal(parts.errors, whole.errors)
    if method == "monte_carlo":
        assert set(parts.snapshots) == {10, 100, 120}
        for k in whole.snapshots:
            np.testing.assert_array_equal(parts.snapshots[k], whole.snapshots[k])
        # the running minimum is monotone in the number of samples
        assert np.all(parts.snapshots[100] <= parts.snapshots[10])
