"""Sampled-data (zero-order hold) verification: verify(controller_period=Delta) and SampledDataError.

References independent of the library: the sampled loop's closed-form recursion on a scalar
loop (its worst-case reachable interval, exact), the continuous loop's closed-form BRT, and
float64 NumPy simulations of held-control trajectories for the effective-error bound itself.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore.sampled_data import MODEL, SampledDataError, check_period
from rovercore.state_error import StateDependentError

# ------------------------------------------------------------------ the scalar loop
# x' = a x + u, u = clip(-K x_hat, -umax, umax), |e| <= eb, failure |x| >= c, horizon T.
# Unsaturated while |x| < c (K (c + eb) < umax). Continuous worst case: x' = (a - K) x + K eb
# (x > 0), x* = K eb / (K - a) > c, so the BRT is |x| >= x_b = x* - (x* - c) e^{(K - a) T}.
# Sampled (period d): x_{k+1} = e^{a d} x_k + beta u_k, beta = (e^{a d} - 1) / a, i.e.
# x_{k+1} = rho x_k - beta K e_k with rho = e^{a d} - beta K in (0, 1): the reachable interval
# from x0 after k samples is [lo_k, hi_k], hi_{k+1} = rho hi_k + beta K eb, lo likewise (exact:
# an increasing affine map of x plus an interval), and within a hold x(t) is monotone in t
# (x' = a x + u_k), so a run fails iff some sample x_k (k <= T / d) has |x_k| >= c.
A, K, EB, C, UMAX, T = 1.0, 3.0, 0.1, 0.12, 0.8, 0.5
GRID = rc.Grid([-0.4], [0.4], [201])
XS = GRID.states()[:, 0]
DX = GRID.spacing[0]


def _loop():
    dyn = rc.ControlAffineDynamics(lambda x, t: A * x, lambda x, t: jnp.ones((1, 1)), [-UMAX], [UMAX])
    ctrl = rc.AnalyticController(lambda xh: -K * xh, monotone=True, name="linear")
    return dyn, ctrl, lambda x: C - jnp.abs(x[0])


def _continuous_edge() -> float:
    xs = K * EB / (K - A)
    return xs - (xs - C) * np.exp((K - A) * T)


def _sampled_unsafe(x0: float, d: float) -> bool:
    N = int(round(T / d))
    assert abs(N * d - T) < 1e-12
    beta = (np.exp(A * d) - 1.0) / A
    rho = np.exp(A * d) - beta * K
    assert 0.0 < rho < 1.0 and K * (C + EB) < UMAX  # the recursion's assumptions
    lo = hi = float(x0)
    for _ in range(N + 1):
        if hi >= C or lo <= -C:
            return True
        hi, lo = rho * hi + beta * K * EB, rho * lo - beta * K * EB
    return False


@pytest.fixture(scope="module")
def scalar():
    dyn, ctrl, fail = _loop()
    run = lambda d: rc.verify(dyn, ctrl, rc.BoxError([EB]), GRID, fail, T, controller_period=d, progress=False)
    return {"continuous": run(None), "run": run}


def test_continuous_reference_matches_its_closed_form(scalar):
    """The test's own premise: the continuous loop's BRT edge is the closed form's (a node)."""
    safe = XS[~scalar["continuous"].brt()]
    assert abs(np.abs(safe).max() - _continuous_edge()) <= DX


@pytest.mark.parametrize("d", [0.1, 0.05, 0.02])
def test_inflated_brt_contains_the_sampled_loops_unsafe_set(scalar, d):
    ver = scalar["run"](d)
    unsafe = np.array([_sampled_unsafe(x, d) for x in XS])
    brt = ver.brt()
    missed = XS[unsafe & ~brt]
    assert missed.size == 0, f"period {d}: sampled-unsafe states called safe: {missed}"
    assert not ver.exact and ver.problem["controller_period"] == d


def test_sampling_matters_here():
    """The check above has teeth: at 10 Hz the sampled loop fails from states the continuous
    loop's BRT calls safe (more than two nodes inside its closed-form edge)."""
    unsafe = np.array([_sampled_unsafe(x, 0.1) for x in XS])
    inside = np.abs(XS) < _continuous_edge() - 2 * DX
    assert np.any(unsafe & inside)


def test_tends_to_the_continuous_brt(scalar):
    cont = scalar["continuous"].brt()
    counts = []
    for d in (0.01, 0.001, 0.0001):
        brt = scalar["run"](d).brt()
        assert np.all(brt[cont]), f"period {d}: the inflated BRT misses states of the continuous one"
        counts.append(int(brt.sum()))
    assert counts == sorted(counts, reverse=True) and counts[0] > int(cont.sum())
    assert counts[-1] - int(cont.sum()) <= 2  # one node per side of the BRT at 0.1 ms


def test_label_and_problem(scalar):
    ver = scalar["run"](0.05)
    cont = scalar["continuous"]
    assert cont.exact  # the continuous answer here is exact; the sampled one never is
    ans = ver.description["answer"]
    assert not ver.exact and ans.startswith("conservative") and "exact" not in ans
    assert MODEL.format(period=0.05) in ans and "period 0.05 s" in ans
    assert ver.description["sampled_data"]["controller_period_s"] == 0.05
    assert ver.description["error"]["type"] == "SampledDataError"
    assert ver.description["error"]["base"] == {"type": "BoxError", "bound": [pytest.approx(EB)]}
    assert isinstance(ver.problem["error"], rc.BoxError)  # the samples' own bound, for the ZOH falsifiers
    assert cont.problem["controller_period"] is None


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf"), 0.6, True, "fast", "0.05", [0.05]])
def test_bad_period(bad):
    dyn, ctrl, fail = _loop()
    with pytest.raises(ValueError, match="controller_period"):
        rc.verify(dyn, ctrl, rc.BoxError([EB]), GRID, fail, T, controller_period=bad, progress=False)


def test_base_must_cover_the_grid_and_not_be_sampled_twice():
    dyn, _, _ = _loop()
    narrow = StateDependentError(lambda x, t: 0.1 + 0.0 * x, [-0.3], [0.3])
    with pytest.raises(ValueError, match="does not cover the grid"):
        SampledDataError(narrow, dyn, 0.01, GRID, T)
    sd = SampledDataError(rc.BoxError([EB]), dyn, 0.01, GRID, T)
    with pytest.raises(ValueError, match="already a sampled-data bound"):
        SampledDataError(sd, dyn, 0.01, GRID, T)
    with pytest.raises(ValueError, match="forward times"):
        sd.sup_box([[0.0]], [[0.1]], 0.0, 2 * T)
    assert check_period(np.float32(0.05), T) == pytest.approx(0.05)


# ------------------------------------------------------------------ the bound against simulations
# A pendulum with a periodic angle and a disturbance (time-invariant, state-dependent base) and
# a time-varying scalar loop with a growing base: held controls anywhere in the limits, errors at
# the base bound's corners, disturbances changing inside a hold; at every instant while the run
# is in the grid, |e_k + x(t_k) - x(t)| <= sup_box over the point x(t) at t.
def _pendulum():
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.stack([x[1], -jnp.sin(x[0])]),
                                   lambda x, t: jnp.array([[0.0], [1.0]]), [-1.5], [1.5],
                                   Gd=lambda x, t: jnp.array([[0.0], [1.0]]), d_lo=[-0.3], d_hi=[0.3])
    grid = rc.Grid([-np.pi, -2.0], [np.pi, 2.0], (41, 41), periodic_dims=(0,))
    base = StateDependentError(lambda x, t: jnp.stack([0.02 + 0.03 * jnp.abs(x[1]), 0.05 + 0.0 * x[0]]),
                               [-np.pi, -2.0], [np.pi, 2.0])
    f = lambda x, t, u, d: np.array([x[1], -np.sin(x[0]) + u[0] + d[0]])
    ebar = lambda x, t: np.array([0.02 + 0.03 * abs(x[1]), 0.05])
    return dyn, grid, base, f, ebar


def _tv_scalar():
    dyn = rc.ControlAffineDynamics(lambda x, t: (0.8 + 0.5 * jnp.sin(6.0 * t)) * x, lambda x, t: jnp.ones((1, 1)),
                                   [-1.0], [1.0])
    grid = rc.Grid([-1.5], [1.5], (61,))
    base = rc.GrowingBoxError([0.2], 0.1)
    f = lambda x, t, u, d: (0.8 + 0.5 * np.sin(6.0 * t)) * x + u
    ebar = lambda x, t: np.array([0.2 * max(t - 0.1, 0.0)])
    return dyn, grid, base, f, ebar


def _simulate(f, ebar, dyn, grid, d, horizon, rng, runs=12, sub=24, law=None):
    """Held-control runs in float64 (RK4 substeps): (instants (R,), states (R, n), effective errors
    (R, n)) at every substep while the run is in the grid's box (periodic axes unwrapped). The held
    control: clip(law(x(t_k) + e_k)) with ``law``, else random in the limits (half at a corner)."""
    n = grid.ndim
    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    per = np.array([grid.is_periodic(i) for i in range(n)])
    u_lo, u_hi = np.asarray(dyn.u_lo, float), np.asarray(dyn.u_hi, float)
    has_d = dyn.Gd is not None
    ts, xs, effs = [], [], []
    for _ in range(runs):
        x = rng.uniform(lo, hi) * 0.9
        t = float(rng.uniform(0.0, 0.5 * d))  # the run starts between two multiples of the period
        alive = True
        while alive and t < horizon - 1e-12:
            tk, xk = t, x.copy()
            ek = ebar(xk, tk) * rng.choice([-1.0, 1.0], n)
            if law is not None:
                uk = np.clip(law(xk + ek), u_lo, u_hi)
            elif rng.random() < 0.5:
                uk = rng.uniform(u_lo, u_hi)
            else:
                uk = np.where(rng.random(len(u_lo)) < 0.5, u_lo, u_hi)
            h = min(d, horizon - t) / sub
            for _ in range(sub):
                dd = rng.uniform(np.asarray(dyn.d_lo, float), np.asarray(dyn.d_hi, float)) if has_d else None
                g = lambda y, s: f(y, s, uk, dd)
                k1 = g(x, t)
                k2 = g(x + 0.5 * h * k1, t + 0.5 * h)
                k3 = g(x + 0.5 * h * k2, t + 0.5 * h)
                k4 = g(x + h * k3, t + h)
                x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
                t += h
                if np.any(~per & ((x < lo) | (x > hi))):
                    alive = False
                    break
                ts.append(t)
                xs.append(x.copy())
                effs.append(ek + xk - x)
    return np.array(ts), np.array(xs), np.array(effs)


# the laws of the runs where the bound knows the controller: the held controls lie in its range
LAWS = {"pendulum_law": (lambda xh: jnp.stack([-1.2 * jnp.sin(xh[0]) - 0.8 * xh[1]]),
                         lambda xh: np.array([-1.2 * np.sin(xh[0]) - 0.8 * xh[1]])),
        "tv_scalar_law": (lambda xh: -0.6 * xh, lambda xh: -0.6 * np.asarray(xh))}


@pytest.mark.parametrize("which", ["pendulum", "tv_scalar", "pendulum_law", "tv_scalar_law"])
def test_effective_error_bound_holds_on_simulated_sampled_runs(which):
    dyn, grid, base, f, ebar = _pendulum() if which.startswith("pendulum") else _tv_scalar()
    d, horizon = 0.1, 1.0
    law = LAWS.get(which)
    ctrl = None if law is None else rc.AnalyticController(law[0], name=which)
    err = SampledDataError(base, dyn, d, grid, horizon, controller=ctrl)
    ts, xs, effs = _simulate(f, ebar, dyn, grid, d, horizon, np.random.default_rng(3),
                             law=None if law is None else law[1])
    assert len(ts) > 500
    wrapped = np.asarray(grid.wrap(xs), float)
    if err.time_invariant:
        groups = [(np.arange(len(ts)), 0.0, horizon)]
    else:  # one sup per instant group: the bound at [t, t + 1/40 s] holds at each t in it
        edges = np.linspace(0.0, horizon, 41)
        k = np.clip(np.searchsorted(edges, ts, side="right") - 1, 0, 39)
        groups = [(np.flatnonzero(k == j), edges[j], edges[j + 1]) for j in range(40) if np.any(k == j)]
    worst, base_only = -np.inf, -np.inf
    for idx, t0, t1 in groups:
        sup = err.sup_box(wrapped[idx], wrapped[idx], t0, t1)
        worst = max(worst, float(np.max(np.abs(effs[idx]) - sup)))
        b = np.stack([ebar(x, t1) for x in xs[idx]])
        base_only = max(base_only, float(np.max(np.abs(effs[idx]) - b)))
    assert worst <= 1e-6, f"{which}: an effective error exceeds the bound by {worst:.3g}"
    assert base_only > 0.01, "negative control: the drift over a hold must exceed the base bound alone"
    if ctrl is not None:  # the law's range is tighter than the limits, and still holds the runs
        loose = SampledDataError(base, dyn, d, grid, horizon)
        pts = wrapped[:256]
        assert np.all(err.sup_box(pts, pts, 0.0, horizon) <= loose.sup_box(pts, pts, 0.0, horizon) + 1e-9)
        assert np.any(err.sup_box(pts, pts, 0.0, horizon) < loose.sup_box(pts, pts, 0.0, horizon) - 1e-3)
    # the pointwise value, the global box and the inf are consistent with the sups
    pts = wrapped[:64]
    at = np.stack([np.asarray(err.at(jnp.asarray(x, jnp.float32), 0.5), float) for x in pts])
    assert np.all(at <= err.sup_box(pts, pts, 0.5, 0.5) + 1e-6)
    assert np.all(err.inf_box(pts, pts, 0.5, 0.5) <= at + 1e-6)
    assert np.all(err.global_sup(0.5, 0.5) >= err.sup_box(pts, pts, 0.5, 0.5) - 1e-6)


def test_traced_global_box_and_scale():
    """Inside compiled code the global box comes from the stored table: >= the concrete one at
    every instant; scaling scales the base part only."""
    dyn, grid, base, _, _ = _tv_scalar()
    err = SampledDataError(base, dyn, 0.05, grid, 1.0)
    traced = jax.jit(lambda e, t: e(t))
    for t in (0.0, 0.13, 0.5, 1.0):
        assert np.all(np.asarray(traced(err, t)) >= err(t) - 1e-6)
    s2 = err.scaled(2.0)
    lo = np.array([[0.3]])
    b1, b2 = err.sup_box(lo, lo, 0.4, 0.5), s2.sup_box(lo, lo, 0.4, 0.5)
    base_part = rc.perception.error_sup(base, 0.35, 0.5, 1)
    np.testing.assert_allclose((b2 - b1)[0], base_part, rtol=1e-5)
    assert np.all(np.asarray(jax.jit(lambda e, s: e.scaled(s)(0.5))(err, 2.0)) >= s2(0.5) - 1e-6)


def test_state_dependent_base_in_verify():
    """A state-dependent base through verify: the sampled answer's BRT contains the continuous one."""
    dyn, ctrl, fail = _loop()
    base = StateDependentError(lambda x, t: 0.06 + 0.3 * jnp.abs(x), [-0.4], [0.4])
    cont = rc.verify(dyn, ctrl, base, GRID, fail, T, progress=False)
    samp = rc.verify(dyn, ctrl, base, GRID, fail, T, controller_period=0.005, progress=False)
    assert np.all(samp.brt()[cont.brt()]) and samp.brt().sum() > cont.brt().sum()
    assert samp.description["error"]["base"]["type"] == "StateDependentError"


def test_concept_page_example_runs():
    """The python block of docs/concepts/sampled_data.md runs (concept pages are not in test_docs)."""
    import pathlib
    import re

    page = pathlib.Path(__file__).resolve().parents[1] / "docs" / "concepts" / "sampled_data.md"
    blocks = re.findall(r"^```python\n(.*?)^```", page.read_text(), re.S | re.M)
    assert blocks
    for code in blocks:
        ns: dict = {"__name__": "sampled_data_example"}
        exec(compile(code, str(page), "exec"), ns)
    assert np.all(ns["sampled"].brt()[ns["continuous"].brt()]) and not ns["sampled"].exact
