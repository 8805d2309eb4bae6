"""A controller defined outside the package, through verify, the falsifiers and counterexample.

The loop: x' = u - D, u = clip(K (R - x_hat), -1, 1), x_hat = x + e, |e| <= EBAR, failure
x <= 0 (l(x) = x). u falls as x_hat grows, so the worst error is always +EBAR, and under it
(u unsaturated on [0, 0.5]) x' = -K (x - X_STAR) with X_STAR = R - EBAR - D / K < 0: from x0
the state reaches 0 within T exactly when x0 <= -X_STAR (e^{K T} - 1), the BRT's edge.
Perfect perception moves the edge to -(R - D / K) (e^{K T} - 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore import falsify
from rovercore.controllers import Controller
from rovercore.rollout import counterexample, rollout

K, R, D, EBAR, T = 1.0, 0.2, 0.5, 0.3, 0.5
X_STAR = R - EBAR - D / K
EDGE = -X_STAR * (np.exp(K * T) - 1.0)  # 0.389: the BRT is x <= EDGE
EDGE_NO_ERROR = -(R - D / K) * (np.exp(K * T) - 1.0)  # 0.195: falsified even with e = 0 below it


class SaturatedLinear(Controller):
    """u = clip(K (R - x_hat)): only ``one`` and ``describe``, not a pytree."""

    name = "saturated linear"

    def one(self, xhat):
        return jnp.clip(K * (R - xhat), -1.0, 1.0)

    def describe(self):
        return {"type": "SaturatedLinear", "gain": K, "reference": R}


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class MonotoneSaturatedLinear(Controller):
    """The same law declared monotone, as a pytree (its corners are evaluated in the solve)."""

    gain: jax.Array = field(default_factory=lambda: jnp.float32(K))
    monotone: bool = field(default=True, metadata=dict(static=True))
    name: str = field(default="monotone saturated linear", metadata=dict(static=True))

    def one(self, xhat):
        return jnp.clip(self.gain * (R - xhat), -1.0, 1.0)

    def describe(self):
        return {"type": "MonotoneSaturatedLinear", "monotone": self.monotone}


def problem():
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.full((1,), -D), lambda x, t: jnp.eye(1), [-1.0], [1.0])
    grid = rc.Grid([-1.0], [2.0], [151])
    return dyn, grid, rc.BoxError([EBAR]), (lambda x: x[0])


@pytest.fixture(scope="module")
def verified():
    dyn, grid, err, failure = problem()
    ctrl = SaturatedLinear()
    ver = rc.verify(dyn, ctrl, err, grid, failure, T, progress=False)
    return dyn, grid, err, failure, ctrl, ver


def test_user_controller_verifies_to_the_closed_form_with_a_conservative_label(verified):
    dyn, grid, err, failure, ctrl, ver = verified
    dx = grid.spacing[0]
    # the default range_bounds is the interval inclusion: sound, labelled conservative
    assert not ver.exact and ver.description["answer"].startswith("conservative")
    assert "interval inclusion" in ver.description["method"]
    assert ver.description["controller"] == ctrl.describe()
    # the BRT's edge where the closed form puts it, within the grid's resolution
    assert not ver.is_safe(np.array([EDGE - 3 * dx]))
    assert ver.is_safe(np.array([EDGE + 3 * dx]))
    brt_nodes = grid.axes[0][ver.brt()]
    assert abs(brt_nodes.max() - EDGE) < 3 * dx


def test_user_controller_through_the_falsifiers_and_counterexample(verified):
    dyn, grid, err, failure, ctrl, ver = verified
    states = np.array([[0.05], [0.3], [EDGE - 0.03], [EDGE + 0.06], [0.8]], np.float32)
    truly_unsafe = states[:, 0] <= EDGE
    dt = 0.05  # ten pieces: the closed form is of the continuous loop, the verdicts hold at any dt
    mc = falsify.monte_carlo(dyn, ctrl, err, failure, states, T, samples=64, dt=dt, progress=False)
    adv = falsify.adversarial(dyn, ctrl, err, failure, states, T, iterations=30, dt=dt, progress=False)
    vg = falsify.value_guided(dyn, ctrl, err, failure, states, ver, dt=dt, progress=False)
    for res in (mc, adv, vg):
        hit = np.asarray(res.confirmed, bool)
        assert not np.any(hit & ~truly_unsafe)  # never falsifies a truly safe state
        assert np.all(~ver.is_safe(states[hit]))  # what is falsified lies inside the BRT
    # below the e = 0 edge any error signal fails; the worst case (+EBAR throughout) fails up to EDGE
    assert np.asarray(mc.confirmed, bool)[0]
    assert np.all(np.asarray(vg.confirmed, bool) == truly_unsafe)
    assert np.asarray(adv.confirmed, bool)[:3].all()
    assert vg.method == "value-guided worst case (corners + gradient search)"
    r = counterexample(ver, np.array([EDGE - 0.03]), dt=dt)
    assert r is not None and r.confirmed and r.min_l <= 0
    np.testing.assert_allclose(r.e, EBAR, atol=1e-6)  # the worst error is +EBAR on every piece
    assert counterexample(ver, np.array([EDGE + 0.06]), dt=dt) is None


def test_monotone_user_controller_is_exact_in_the_solve():
    dyn, grid, err, failure = problem()
    ver = rc.verify(dyn, MonotoneSaturatedLinear(), err, grid, failure, T, progress=False)
    assert ver.exact and "corners" in ver.description["method"]
    dx = grid.spacing[0]
    assert not ver.is_safe(np.array([EDGE - 3 * dx])) and ver.is_safe(np.array([EDGE + 3 * dx]))
    # declared monotone but not a pytree: the solve cannot take it, and says how to fix it
    plain = SaturatedLinear()
    plain.monotone = True
    with pytest.raises(TypeError, match="pytree"):
        rc.verify(dyn, plain, err, grid, failure, T, progress=False)


class Wiggle(Controller):
    """A law that is not monotone: u = sin(3 x_0) x_1 + x_0^2 (m = 1)."""

    def one(self, xhat):
        return jnp.sin(3.0 * xhat[0]) * xhat[1] + xhat[0] ** 2

    def describe(self):
        return {"type": "Wiggle"}


def test_default_range_bounds_contain_dense_samples():
    grid = rc.Grid([-1.0, -1.0], [1.0, 1.0], [9, 7])
    ebars = np.array([[0.1, 0.2], [0.3, 0.05]])
    rb = Wiggle().range_bounds(grid, ebars, jnp.full((1,), -jnp.inf), jnp.full((1,), jnp.inf))
    assert rb.lo.shape == (2, 9, 7, 1) and not rb.exact
    x = grid.states(np.float32)
    rng = np.random.default_rng(0)
    law = jax.jit(Wiggle())
    for k, e in enumerate(ebars):
        lo, hi = np.asarray(rb.lo[k, ..., 0]), np.asarray(rb.hi[k, ..., 0])
        for _ in range(200):
            u = np.asarray(law(x + rng.uniform(-1, 1, x.shape).astype(np.float32) * e))[..., 0]
            assert np.all(u >= lo - 1e-5) and np.all(u <= hi + 1e-5)
    # control_set builds its boxes from the same method
    cs = rc.control_set(Wiggle(), rc.BoxError(ebars[0]), grid)
    assert not cs.exact and "interval inclusion" in cs.method
    np.testing.assert_array_equal(np.asarray(cs.lo[0]), np.asarray(rb.lo[0]))
    np.testing.assert_array_equal(np.asarray(cs.hi[0]), np.asarray(rb.hi[0]))


class OwnBounds(SaturatedLinear):
    """The law with its own range_bounds, spoiled in one of several ways."""

    def __init__(self, spoil):
        self.spoil = spoil

    def range_bounds(self, grid, ebars, u_lo, u_hi, *, progress=True, parallel=None):
        x = jnp.asarray(grid.states(np.float32))  # (*shape, 1)
        e = jnp.asarray(ebars, jnp.float32)[:, None, :]  # (K, 1, 1)
        lo, hi = jnp.clip(K * (R - (x + e)), u_lo, u_hi), jnp.clip(K * (R - (x - e)), u_lo, u_hi)
        if self.spoil == "nan":
            lo = lo.at[0, 3].set(jnp.nan)
        elif self.spoil == "swap":
            lo, hi = hi, lo
        elif self.spoil == "narrow":  # ignores the error: the law at the node alone
            lo = hi = jnp.clip(K * (R - x), u_lo, u_hi)[None].repeat(len(ebars), 0)
        return rc.RangeBounds(lo, hi, exact=True, method="own")


@pytest.mark.parametrize("spoil, message", [("nan", "NaN bounds or lo > hi"), ("swap", "NaN bounds or lo > hi"),
                                            ("narrow", "range_bounds is unsound")])
def test_a_wrong_own_range_bound_is_refused(spoil, message):
    dyn, grid, err, fail = problem()
    with pytest.raises(ValueError, match=message):
        rc.control_set(OwnBounds(spoil), err, grid, dynamics=dyn)


def test_a_right_own_range_bound_is_used_as_it_is():
    dyn, grid, err, fail = problem()
    cs = rc.control_set(OwnBounds(None), err, grid, dynamics=dyn)
    assert cs.exact and cs.method == "own"
    ref = rc.control_set(SaturatedLinear(), err, grid, dynamics=dyn)  # the interval inclusion
    np.testing.assert_allclose(np.asarray(cs.lo), np.asarray(ref.lo), atol=1e-6)
    np.testing.assert_allclose(np.asarray(cs.hi), np.asarray(ref.hi), atol=1e-6)


@pytest.mark.parametrize("law, message", [(lambda xh: jnp.stack([xh[0], xh[1]]), "gives 2 control"),
                                          (lambda xh: -xh[2], "indexes outside")])
def test_falsifiers_and_rollouts_refuse_a_controller_that_does_not_fit(law, message):
    """A wrong output count or a read of a component the state lacks: the same clear error from
    every falsifier and the rollout as from verify (JAX would clamp the index silently)."""
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.zeros(2), lambda x, t: jnp.ones((2, 1)), [-1.0], [1.0])
    ctrl = rc.AnalyticController(law, name="misfit")
    err, fail, states = rc.BoxError([0.1, 0.1]), (lambda x: x[0] + 2.0), np.zeros((3, 2))
    calls = (lambda: falsify.monte_carlo(dyn, ctrl, err, fail, states, 0.2, samples=10, dt=0.1, progress=False),
             lambda: falsify.adversarial(dyn, ctrl, err, fail, states, 0.2, dt=0.1, progress=False),
             lambda: rollout(dyn, ctrl, err, fail, states[0], 0.2, policy="random", dt=0.1))
    for call in calls:
        with pytest.raises(ValueError, match=message):
            call()


def test_a_refuted_monotone_claim_is_named_in_the_verification_label():
    dyn, grid, err, fail = problem()
    wavy = rc.AnalyticController(lambda xh: jnp.sin(8.0 * xh[0]), monotone=True, name="wavy")
    with pytest.warns(UserWarning, match="declared monotone"):
        ver = rc.verify(dyn, wavy, err, grid, fail, T, progress=False)
    assert "refuted by sampling" in ver.description["method"]
    assert not ver.exact and ver.description["answer"].startswith("conservative")
